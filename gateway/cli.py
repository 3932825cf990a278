"""The `kambara` command. Subcommands live in their own modules and are found here by name,
so adding one is one line in SUBCOMMANDS: "name": ("module", "help").

Each module provides ``add_arguments(parser)`` and ``run(args) -> int`` (the exit code).
Exit codes: 0 success, 1 runtime failure, 2 bad usage or configuration (argparse's own 2).
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("tools.sim.cli", "run the simulated Kambara and write captures and truth"),
    "bridge": ("gateway.services.mavlink.cli", "serve MAVLink 2 (QGroundControl, MAVProxy, MAVSDK) from the state on Zenoh"),
    "calibrate": ("tools.calibration.cli", "fit MotionPak bias and sensitivity against robot-arm poses (paper section 5)"),
    "run": ("gateway.services.service", "run the onboard gateway (drivers, estimator, MAVLink bridge); --sim on the simulator"),
    "router": ("gateway.services.router", "run the surface Zenoh router for the tether"),
    "record": ("gateway.services.recorder", "record every sample, state and health message to MCAP"),
    "echo": ("gateway.services.surface", "decode and print the messages on a key"),
    "status": ("gateway.services.surface", "live view of drivers, estimator, supervisor and ground-station links"),
    "replay": ("tools.replay", "run the decoders and the estimator over CAN/TCM2 captures to a state CSV"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="kambara", description="Kambara AUV gateway")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    argv = sys.argv[1:] if argv is None else argv
    # Import only the module of the subcommand asked for: start-up stays fast.
    wanted = next((a for a in argv if not a.startswith("-")), None)
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        if name == wanted:
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from gateway.contract.config import ConfigError
    try:
        return int(args._run(args) or 0)
    except ConfigError as e:
        print(f"kambara {args.command}: configuration error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
