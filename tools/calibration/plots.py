"""PNG figures in the manner of the paper's figures 3-6 (and the compass figure), matplotlib Agg.

fig3_accel.png       arm-derived vs MotionPak specific force (Z on top, as figure 3), all axes
fig3_gyro.png        the same for the rate gyro
fig4_velocity.png    accelerometer-integrated velocity (nominal, calibrated) vs the arm
fig5_position.png    accelerometer-integrated position vs the arm (figure 5's dashed: no bias)
fig6_attitude.png    gyro-integrated Euler angles vs the arm
fig7_tcm2.png        TCM2 roll/pitch vs the arm and the accelerometer-aware inclinometer model
"""
from __future__ import annotations

from pathlib import Path


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


AX = "XYZ"


def write_plots(result, out_dir) -> list[str]:
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    C = result.comparison
    t = C.t_s - C.t_s[0]
    files = []
    form = result.report["form"]
    fa, fg = result.fit("accel"), result.fit("gyro")

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        files.append(name)

    truth_f = C.force_true(result.lever_arm_m)
    for name, truth, raw, fit, unit in (("fig3_accel.png", truth_f, C.accel, fa, "m/s$^2$"),
                                        ("fig3_gyro.png", C.rate_true, C.gyro, fg, "rad/s")):
        cal = fit.correct(raw, C.temperature_c)
        fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
        for row, i in enumerate((2, 0, 1)):
            ax = axes[row]
            ax.plot(t, truth[:, i], "k-", lw=1.2, label="arm (differentiator)")
            ax.plot(t, raw[:, i], "b:", lw=1, label="MotionPak, nominal transfer")
            ax.plot(t, cal[:, i], "r--", lw=1, label=f"MotionPak, calibrated ({form})")
            ax.set_ylabel(f"{AX[i]} {unit}")
            ax.grid(alpha=0.3)
        axes[0].legend(loc="upper right", fontsize=8)
        axes[0].set_title(f"{'Specific force' if fit.kind == 'accel' else 'Angular rate'} from the arm vs the "
                          f"MotionPak (low-passed at {C.cutoff_hz:.2f} Hz, both)")
        axes[-1].set_xlabel("time (s)")
        save(fig, name)

    vp = result.traces.get("velocity_position", {})
    if vp.get("nominal") and vp.get("calibrated"):
        for k, name, what, unit in ((0, "fig4_velocity.png", "velocity", "m/s"), (1, "fig5_position.png", "position", "m")):
            fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
            truth_tr = vp["calibrated"][k]
            for i in range(3):
                ax = axes[i]
                ax.plot(truth_tr.t_s, truth_tr.truth[:, i], "k-", lw=1.5, label="arm")
                for var, style in (("nominal", "b:"), ("bias_only", "g-."), ("calibrated", "r--")):
                    tr = vp.get(var)
                    if tr:
                        ax.plot(tr[k].t_s, tr[k].estimate[:, i], style, lw=1, label=f"MotionPak, {var.replace('_', ' ')}")
                ax.set_ylabel(f"{what} {AX[i]} ({unit})")
                ax.grid(alpha=0.3)
            axes[0].legend(fontsize=8)
            axes[0].set_title(f"Accelerometer-integrated {what} vs the arm ({{W}}, arm attitude), first window")
            axes[-1].set_xlabel("time from the window start (s)")
            save(fig, name)

    at = result.traces.get("attitude", {})
    if at.get("calibrated"):
        fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
        tr = at["calibrated"]
        for i, lab in enumerate(("roll", "pitch", "yaw")):
            ax = axes[i]
            ax.plot(tr.t_s, tr.truth[:, i], "b-", lw=1.5, label="arm")
            ax.plot(tr.t_s, tr.estimate[:, i], "r--", lw=1, label="gyro, calibrated")
            if at.get("nominal"):
                ax.plot(at["nominal"].t_s, at["nominal"].estimate[:, i], "g:", lw=1, label="gyro, nominal")
            ax.set_ylabel(f"{lab} (deg)")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        axes[0].set_title("Euler angles from the arm vs from the integrated rate gyro (figure 6)")
        axes[-1].set_xlabel("time from the window start (s)")
        save(fig, "fig6_attitude.png")

    tc = result.traces.get("tcm2")
    if tc:
        fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
        for ax, key, lab in ((axes[0], "roll", "roll"), (axes[1], "pitch", "pitch")):
            ax.plot(tc["t_s"], tc[f"{key}_arm"], "k-", lw=1.2, label="arm")
            ax.plot(tc["t_s"], tc[f"{key}_model"], "g--", lw=1, label="predicted inclinometer (specific force)")
            ax.plot(tc["t_s"], tc[key], "b.", ms=2, label="TCM2")
            ax.set_ylabel(f"{lab} (deg)")
            ax.grid(alpha=0.3)
        axes[2].plot(tc["t_s"], tc["heading_arm"], "k-", lw=1.2, label="arm (magnetic)")
        axes[2].plot(tc["t_s"], tc["heading"], "b.", ms=2, label="TCM2")
        axes[2].set_ylabel("heading (deg)")
        axes[2].grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        axes[2].legend(fontsize=8)
        axes[0].set_title("TCM2 against the arm, mapped to the module's conventions")
        axes[-1].set_xlabel("time (s)")
        save(fig, "fig7_tcm2.png")
    return files
