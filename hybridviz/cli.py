"""The command line: ``python app.py [serve|snapshot|simulate|bench|load|soak|hostcheck] ...``.

Every user error prints one line ``error: ...`` on stderr and exits with code 2, never a traceback.
Commands other than ``snapshot`` live in their own modules (imported only when used), each with
``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
import importlib
import sys
from pathlib import Path

from hybridviz.errors import HybridvizError

COMMANDS = {
    "serve": ("hybridviz.ui.server", "start the browser app (the default command)"),
    "snapshot": ("hybridviz.cli", "write a snapshot of a scene, or check one"),
    "simulate": ("hybridviz.tools.simulate", "run the hybrid controller in the pymunk plant, headless"),
    "bench": ("hybridviz.tools.bench", "measure analysis refresh, control step, real-time factor, memory"),
    "load": ("hybridviz.tools.load", "simulate a class of students against a live server on 127.0.0.1"),
    "soak": ("hybridviz.tools.soak", "many analysis refreshes, simulated minutes and tabs that come and go; "
             "memory before and after"),
    "hostcheck": ("hybridviz.tools.hostcheck", "is this machine steady? the same work on every core, window by window"),
}
MODES = ("west_asada", "p_ap", "selection", "no_force")


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line and exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse's name
        sys.stderr.write(f"error: {self.prog}: {message} (see --help)\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    """Return the parser of every command (argument parsing only: nothing heavy is imported)."""
    parser = _Parser(prog="python app.py", description="hybridviz: West & Asada (1985) hybrid "
                     "position/force control, taught in the browser.")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)
    adders = {"serve": _serve_arguments, "snapshot": add_arguments, "simulate": _simulate_arguments,
              "bench": _bench_arguments, "load": _load_arguments, "soak": _soak_arguments,
              "hostcheck": _hostcheck_arguments}
    for name, (_, help_text) in COMMANDS.items():
        adders[name](sub.add_parser(name, help=help_text, description=help_text))
    return parser


def port_number(text: str) -> int:
    """A TCP port, 0-65535 (0: any free port)."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number from 0 to 65535, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number from 0 to 65535, got {port}")
    return port


def host_address(text: str) -> str:
    """An IP address to listen on (or localhost); a name would need a DNS look-up, which can hang."""
    import ipaddress

    if text == "localhost":
        return "127.0.0.1"
    try:
        return str(ipaddress.ip_address(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an IP address of this machine such as 127.0.0.1 (this "
                                         f"machine only) or 0.0.0.0 (every network), got {text!r}") from None


def _serve_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", type=host_address, default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; 0.0.0.0 for a classroom network)")
    p.add_argument("--port", type=port_number, default=8080, help="port (default 8080)")
    p.add_argument("--scene", default="jig_hand",
                   help="the scene a new tab opens: an id, or the path of a .toml file (default jig_hand)")
    p.add_argument("--scenes", metavar="DIR", help="the folder of the scenes the tabs offer (default scenes/)")


def _simulate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", default="jig_hand", help="scene id or path (default jig_hand)")
    p.add_argument("--mode", choices=MODES, default="west_asada", help="controller mode")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the scene task's "
                   "duration plus its settling time)")
    p.add_argument("--out", type=Path, help="write the summary JSON here and the time series beside it (.npz)")


def _bench_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--repetitions", type=int, default=2000, help="repetitions per figure")
    p.add_argument("--scene", action="append", help="only this scene (repeatable)")


def _load_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clients", type=int, default=30, help="simulated students (default 30)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of load (default 60)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")


def _soak_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--refreshes", type=int, default=100_000, help="analysis refreshes")
    p.add_argument("--minutes", type=float, default=10.0, help="simulated minutes")
    p.add_argument("--clients", type=int, default=200,
                   help="tabs that connect and close during their build (default 200; 0: none)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")


def _hostcheck_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=60.0, help="seconds to measure (default 60)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")


def _module(name: str):
    return sys.modules[__name__] if name == __name__ else importlib.import_module(name)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
        argv = ["serve", *argv]
    args = build_parser().parse_args(argv)
    try:
        module = _module(COMMANDS[args.command][0])
        runner = getattr(module, f"run_{args.command}", None) or module.run
        return int(runner(args) or 0)
    except HybridvizError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        return 130


# --------------------------------------------------------------------------------------------------
# snapshot


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", help="scene id (a file in scenes/) or a path to a .toml file; with --check, "
                   "the file of a snapshot's scene that is not in scenes/")
    p.add_argument("--scenes", metavar="DIR", help="the folder of the scenes (default scenes/)")
    p.add_argument("--dr", nargs=3, type=float, metavar=("DX", "DY", "DPHI"),
                   help="requested end-effector motion [m, m, rad] (default: the scene's)")
    p.add_argument("--essential-position", nargs="*", metavar="AXIS",
                   help="essential position axes from x y phi (default: the scene's)")
    p.add_argument("--essential-force", nargs="*", metavar="AXIS",
                   help="essential force axes from fx fy mz, CONTACT.fx ... with several contacts")
    p.add_argument("--contact-force", nargs="+", type=float, metavar="F",
                   help="requested contact wrench, 3 numbers per contact [N, N, N m]")
    p.add_argument("--inverse", choices=("moore_penrose", "one_two"), default="moore_penrose",
                   help="the generalized inverse in (11) and (29)/(30)")
    p.add_argument("--metric", choices=("identity", "mass"), default="identity",
                   help="the joint-space metric of P_ap (11): the paper's identity or the mass matrix (MR 11.6)")
    p.add_argument("--out", type=Path, help="write the snapshot here (default: standard output)")
    p.add_argument("--check", type=Path, metavar="SNAPSHOT",
                   help="recompute a snapshot and report every mismatch (exit 0 when it agrees)")


def run(args: argparse.Namespace) -> int:
    from hybridviz import snapshot
    from hybridviz.analysis import Settings, analyze
    from hybridviz.mechanism import Mechanism
    from hybridviz.catalog import from_command_line

    scenes, scene_id = from_command_line(args.scene, args.scenes)
    if args.check is not None:
        try:
            text = args.check.read_bytes()
        except OSError as exc:
            raise HybridvizError(f"cannot read {args.check}: {exc.strerror}") from None
        except ValueError:  # a NUL byte in the path
            raise HybridvizError(f"cannot read {args.check!r}: not a file name") from None
        try:
            mismatches = snapshot.check(text, scenes, source=str(args.check))
        except HybridvizError as exc:
            if "field 'scene': unknown scene" not in str(exc):
                raise
            raise HybridvizError(f"{exc}; for a snapshot of a scene given by path, give that path again "
                                 "with --scene PATH (or its folder with --scenes DIR)") from None
        if mismatches:
            for line in mismatches:
                sys.stdout.write(f"mismatch: {line}\n")
            sys.stderr.write(f"error: {args.check}: {len(mismatches)} numbers disagree with the "
                             "recomputation\n")
            return 2
        sys.stdout.write(f"{args.check}: every number agrees with the recomputation\n")
        return 0
    if scene_id is None:
        raise HybridvizError("snapshot needs --scene NAME (or --check FILE)")
    scene = scenes.load(scene_id)
    mechanism = Mechanism(scene)
    settings = Settings.from_scene(scene).with_names(
        scene, position=None if args.essential_position is None else tuple(args.essential_position),
        force=None if args.essential_force is None else tuple(args.essential_force))
    if args.contact_force is not None:
        if len(args.contact_force) != 3 * len(scene.contacts):
            raise HybridvizError(f"--contact-force needs {3 * len(scene.contacts)} numbers for scene "
                                 f"{scene.id!r}, got {len(args.contact_force)}")
        settings = replace(settings, contact_force=tuple(args.contact_force))
    settings = replace(settings, inverse=args.inverse, metric=args.metric)
    dr = scene.dr if args.dr is None else args.dr
    analysis = analyze(mechanism, mechanism.q_start, dr, settings)
    text = snapshot.dumps(mechanism, analysis)
    if args.out is None:
        sys.stdout.write(text + "\n")
    else:
        try:
            args.out.write_text(text + "\n", encoding="utf-8")
        except OSError as exc:
            raise HybridvizError(f"cannot write {args.out}: {exc.strerror}") from None
    return 0
