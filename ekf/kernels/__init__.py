"""Compiled (numba) kernels of the Kambara EKF's 100 Hz path, on plain numpy arrays so that
other numba code (ekf/conversion.py, ekf/sample_loop.py) can call them too:

- layout.py: every shared array's fields (names, sizes, units) and the offsets the kernels use;
- quaternion.py: rotations on plain floats;
- models.py: the process and sensor models and their Jacobians (the single implementation:
  ekf/dynamics.py and ekf/sensors.py call them);
- propagation.py: the two predicts; updates.py: each sensor's rows and the Kalman update;
  censored_depth.py: the depth gauge at the surface; sparse.py: their shared products;
- outputs.py: Euler angles and their sds, the health check;
- model_step.py: the process model's RK4 step (ekf/dynamics.py VehicleModel.step: the
  simulator's truth).

KambaraEKF (ekf/filter.py) keeps the filter's bookkeeping (modes, filterpy attributes,
Innovation records) and makes one call per predict and one per update: from Python a call
costs ~0.3 us plus ~0.05 us per array argument, so it passes its arrays as views of one
buffer (``mem``, layout.MEM; the ``*_mem`` entries and ``update`` unpack it).

Arrays (all float64, C order):

- ``par``: the parameters, one vector (layout.PARAMS), filled once from the configuration.
- ``xn``: the nominal state (layout.NOMINAL); ``P``: the covariance of the error state
  (layout.ERROR, ERR_SIZE x ERR_SIZE).
- ``F``: the step's transition matrix; ``A``: the mode's continuous error dynamics (their
  constant entries set once by the filter, the rest written here).
- ``carry``: what the filter carries between steps (layout.CARRY): thruster forces after the
  lag, the process model's dnu/dt, the thrust-gain rows, the cached model Jacobian and its
  age, the model-error spreads.
- ``work``: scratch and the last update's H, y, R, S, its Cholesky factor and L^-1 H P
  (layout.WORK), from which KambaraEKF gives filterpy's y, S, SI and K.

Covariance shortcuts (the same numbers as the dense products, up to the order of summation):
F is the identity but for its first ERR_DYNAMIC rows (v, w, r, theta) and a few diagonal
entries, so F P F^T costs ~6k multiply-adds instead of two dense 42x42 products (148k); H P
runs over H's non-zeros; P is kept exactly symmetric (upper triangle computed, then
mirrored). No fastmath: IEEE results, reproducible.

Cold start: numba links every callee into each entry compiled and LLVM inlines it at each
call, so the entries are few (fuse has one call site, in ``update``, where its row count is
not a constant) and helpers that get constant int arguments are inlined by numba into
their callers (layout.inlined: numba would compile one per constant, and each entry of its
own is one more to load from the cache at start-up). numba freezes globals at compile
time and checks only a function's own file for changes, so every module here is in
gateway/kernel_cache.py's KERNEL_SOURCES, the cache's key; g comes in ``par``.
"""
