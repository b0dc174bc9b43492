"""The ``lqrtree`` command line (SPEC §3): build, evaluate, simulate, plot."""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np


class UserError(Exception):
    """A mistake in the command's input: reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own errors follow the same one-line rule
        raise UserError(message)


def _positive_int(name):
    def conv(s):
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {s!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"{name} must be at least 1, got {v}")
        return v
    return conv


def _int(name):
    def conv(s):
        try:
            return int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {s!r}") from None
    return conv


def _nonneg_float(name):
    def conv(s):
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {s!r}") from None
        if not math.isfinite(v) or v < 0:
            raise argparse.ArgumentTypeError(f"{name} must be a finite number >= 0, got {s!r}")
        return v
    return conv


def _positive_float(name):
    base = _nonneg_float(name)

    def conv(s):
        v = base(s)
        if v <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {s!r}")
        return v
    return conv


def parse_vector(text: str, n: int, what: str = "--x0") -> np.ndarray:
    """'v1,v2,...' with exactly n finite numbers."""
    parts = [p.strip() for p in text.split(",")]
    try:
        vals = np.array([float(p) for p in parts])
    except ValueError:
        raise UserError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise UserError(f"{what} needs {n} values for this system, got {len(vals)}")
    if not np.all(np.isfinite(vals)):
        raise UserError(f"{what} must be finite numbers (no NaN or inf), got {text!r}")
    return vals


def _parser() -> argparse.ArgumentParser:
    from . import __version__
    from .systems import SYSTEMS
    from .funnels.verifiers import VERIFIERS
    p = _Parser(prog="lqrtree", description="Feedback motion planning with LQR-trees.")
    p.add_argument("--version", action="version", version=f"lqrtree {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    b = sub.add_parser("build", help="grow a tree and write DIR/tree.npz and DIR/report.json")
    b.add_argument("system", choices=list(SYSTEMS), metavar="SYSTEM",
                   help=f"one of: {', '.join(SYSTEMS)}")
    b.add_argument("--out", required=True, metavar="DIR", help="output directory")
    b.add_argument("--seed", type=_int("--seed"), default=0, help="random seed (default 0)")
    b.add_argument("--verifier", choices=list(VERIFIERS), default=None,
                   help="funnel verifier (default: the system's documented default; the walker's: simulation)")
    b.add_argument("--funnels", choices=["fitted", "riccati"], default=None,
                   help="funnel shapes: fitted to the controllers' rollouts (walkers, simulation verifier; the "
                        "walker's default) or the TVLQR's S scaled by the verifier's level (the paper's; the "
                        "default elsewhere and with --verifier sampling or sos); docs/walker.md")
    b.add_argument("--max-iter", type=_positive_int("--max-iter"), default=500,
                   help="stop after this many consecutive covered-or-failed samples (default 500)")
    b.add_argument("--workers", type=_positive_int("--workers"), default=1,
                   help="worker processes for extensions (default 1)")
    b.add_argument("--executor", choices=["processes", "ray"], default=None,
                   help="where the workers run: local processes (default) or Ray tasks "
                        "(pip install 'lqrtree[cluster]'; LQRTREE_RAY=1 is an alias)")
    b.add_argument("--address", default=None, metavar="ADDR",
                   help="the Ray cluster to run on (default: RAY_ADDRESS, else a local Ray)")
    b.add_argument("--resume", action="store_true",
                   help="continue the build checkpointed in DIR (same seed, options and workers)")
    b.add_argument("--time-limit", type=_positive_float("--time-limit"), default=None, metavar="S",
                   help="stop after S seconds of wall time even if not converged (default: none)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")

    e = sub.add_parser("evaluate", help="run the policy from random states of the evaluation region")
    e.add_argument("dir", metavar="DIR")
    e.add_argument("--samples", type=_positive_int("--samples"), required=True)
    e.add_argument("--seed", type=_int("--seed"), required=True)
    e.add_argument("--noise", type=_nonneg_float("--noise"), default=0.0, metavar="SIGMA",
                   help="white noise on the velocities' derivative (SPEC §6; default 0)")
    e.add_argument("--inside", action="store_true",
                   help="draw the states inside the tree's funnels, not from the evaluation region "
                        "(measures the certificates' soundness on as many states as --samples)")
    e.add_argument("--entry", choices=["nearest", "simulation"], default=None,
                   help="how a state that no funnel holds picks the funnel to follow: the nearest (least "
                        "V/rho) or the first of the nearest candidates whose rollout on the model "
                        "enters the goal (docs/walker.md; default: the system's, simulation for "
                        "the walker)")
    e.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    e.add_argument("--quiet", action="store_true", help="no progress bar")

    s = sub.add_parser("simulate", help="one closed-loop simulation from --x0")
    s.add_argument("dir", metavar="DIR")
    s.add_argument("--x0", required=True, metavar="V1,V2,...")
    s.add_argument("--noise", type=_nonneg_float("--noise"), default=0.0, metavar="SIGMA")
    s.add_argument("--duration", type=_positive_float("--duration"), default=None, metavar="T")
    s.add_argument("--seed", type=_int("--seed"), default=0)
    s.add_argument("--plot", metavar="FILE", help="PNG of the trajectory over the funnels")
    s.add_argument("--animate", metavar="FILE", help="GIF animation of the motion")
    s.add_argument("--entry", choices=["nearest", "simulation"], default=None,
                   help="as evaluate's --entry")
    s.add_argument("--json", action="store_true", help="print the result as JSON")

    lc = sub.add_parser("limit-cycle", help="find a walker's limit cycle, its periodic Riccati and funnel")
    lc.add_argument("--out", required=True, metavar="DIR")
    lc.add_argument("--system", default="compass-gait", choices=["compass-gait"])
    lc.add_argument("--verifier", choices=["sampling", "sos"], default="sampling",
                    help="sos: also certify the core on the return map's Taylor model by SoS "
                         "(about 40 s more; default: sampling, the rollouts' certificate alone)")
    lc.add_argument("--step-length", type=_positive_float("--step-length"), default=None, metavar="M",
                    help="toe-to-toe step length [m] (default 0.35)")
    lc.add_argument("--speed", type=_positive_float("--speed"), default=None, metavar="M_S",
                    help="walking speed [m/s] (default 0.4; fixes the period)")
    lc.add_argument("--free-period", action="store_true", help="leave the period free (minimum effort)")
    lc.add_argument("--jump", choices=["saltation", "reset"], default="saltation",
                    help="impact linearisation of the Riccati jump (default saltation)")
    lc.add_argument("--seed", type=_int("--seed"), default=0)

    pl = sub.add_parser("plot", help="funnels and trajectories of the tree, PNG")
    pl.add_argument("dir", metavar="DIR")
    pl.add_argument("--out", required=True, metavar="FILE")
    return p


def _load(path: str):
    from .tree import TreeFileError, load
    try:
        return load(path)
    except TreeFileError as exc:
        raise UserError(str(exc)) from None


def _writable_file(path: str, ext: str, what: str) -> None:
    if not path.lower().endswith(ext):
        raise UserError(f"{what} must name a {ext} file, got {path!r}")
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise UserError(f"{what}: directory {d} does not exist")


def _atomic_json(path: str, obj: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:           # open() gives the umask's permissions
        json.dump(obj, fh, indent=2)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _checkpoint_interval() -> float:
    text = os.environ.get("LQRTREE_CHECKPOINT_S", "30")
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not math.isfinite(v) or v < 0:
        raise UserError(f"LQRTREE_CHECKPOINT_S must be a number of seconds >= 0, got {text!r}")
    return v


def cmd_build(a) -> int:
    from .checkpoint import CheckpointError, read_checkpoint, write_checkpoint
    from .planner import build, build_options
    from .progress import BuildProgress
    from .systems import get_system
    import gc
    gc.freeze()         # the modules' objects out of the collector's sweeps (they stay)
    sys_ = get_system(a.system)
    out = a.out
    if os.path.exists(out) and not os.path.isdir(out):
        raise UserError(f"--out {out!r} exists and is not a directory")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create --out directory {out!r}: {exc.strerror}") from None
    try:
        opts = build_options(sys_, verifier=a.verifier, funnels=a.funnels, seed=a.seed, max_iter=a.max_iter,
                             workers=a.workers, time_limit_s=a.time_limit)
    except ValueError as exc:
        raise UserError(str(exc).replace("funnels '", "--funnels '")) from None
    every_s = _checkpoint_interval()
    executor = a.executor or ("ray" if os.environ.get("LQRTREE_RAY") == "1" else "processes")
    if a.address and executor != "ray":
        raise UserError("--address names a Ray cluster: it needs --executor ray")
    from .lock import FolderBusy, FolderLock
    try:
        lock = FolderLock(out)        # one build per folder: held until the build ends
    except FolderBusy as exc:
        raise UserError(str(exc)) from None
    resume = None
    if a.resume:
        try:
            resume = read_checkpoint(out, sys_, opts)
        except CheckpointError as exc:
            raise UserError(f"--resume: {exc}") from None

    def save(tree, rep, state):
        write_checkpoint(out, tree, opts, state)
        _atomic_json(os.path.join(out, "report.json"), rep.to_json())

    bar = BuildProgress(a.max_iter, disable=a.quiet)
    try:
        tree, rep = build(sys_, opts, progress=bar.update, checkpoint=save, checkpoint_every_s=every_s,
                          resume=resume, executor=executor, address=a.address)
    except (NotImplementedError, RuntimeError) as exc:    # e.g. no gait, or no certified cycle funnel
        raise UserError((str(exc) or type(exc).__name__).splitlines()[0]) from None
    except OSError as exc:               # e.g. a full disk: the last checkpoint stays intact
        raise UserError(f"cannot write to {out}: {exc.strerror or exc}") from None
    finally:
        bar.close()
        lock.release()
    if rep.interrupted:
        print(f"interrupted: partial tree with {rep.nodes} nodes saved to {out}", file=sys.stderr)
        return 130
    if not a.quiet:
        print(f"{rep.system}: {rep.nodes} nodes from {rep.samples} samples in {rep.wall_time_s:.1f} s "
              f"({'converged' if rep.converged else 'not converged'}); wrote {out}/tree.npz, {out}/report.json",
              file=sys.stderr)
    return 0


def _entry(choice: str | None) -> bool | None:
    """--entry: None (the system's default), or whether states in no funnel choose by simulation."""
    return None if choice is None else choice == "simulation"


def cmd_evaluate(a) -> int:
    from .evaluation import evaluate, json_safe
    tree = _load(a.dir)
    res = evaluate(tree, a.samples, a.seed, a.noise, progress=not a.quiet, inside=a.inside,
                   entry=_entry(a.entry))
    if a.json:
        print(json.dumps(json_safe(res), allow_nan=False))
    else:
        for k, v in res.items():
            print(f"{k:28s} {v}")
    return 0


def cmd_simulate(a) -> int:
    from .evaluation import json_safe, rollouts, success
    tree = _load(a.dir)
    x0 = parse_vector(a.x0, tree.system.n)
    if a.plot:
        _writable_file(a.plot, ".png", "--plot")
    if a.animate:
        _writable_file(a.animate, ".gif", "--animate")
    duration = a.duration or tree.horizon()
    roll = rollouts(tree, x0[None], sigma=a.noise, seed=a.seed, duration=duration, entry=_entry(a.entry))
    ok = bool(success(tree, roll, a.noise)[0])
    res = {"x0": x0.tolist(), "duration_s": duration, "success": ok,
           "success_test": tree.goal.success_test(tree.system, a.noise),
           "in_funnel_at_start": tree.contains(x0),
           "impacts": int(roll.impacts[0]), "fallen": bool(roll.fallen[0]),
           "x_final": roll.x[0, -1].tolist()}
    if a.plot:
        from .plots import plot_rollout
        plot_rollout(tree, roll, a.plot)
        res["plot"] = a.plot
    if a.animate:
        from .plots import animate_rollout
        animate_rollout(tree, roll, a.animate)
        res["animation"] = a.animate
    if a.json:
        print(json.dumps(json_safe(res), allow_nan=False))
    else:
        for k, v in res.items():
            print(f"{k:20s} {v}")
    return 0


def cmd_plot(a) -> int:
    from .plots import plot_tree
    tree = _load(a.dir)
    _writable_file(a.out, ".png", "--out")
    plot_tree(tree, a.out)
    print(f"wrote {a.out}", file=sys.stderr)
    return 0


def cmd_limit_cycle(a) -> int:
    from .funnels.options import VerifierOptions
    from .goal.certify import goal_cycle
    from .goal.gait import GaitOptions
    from .systems import get_system
    sys_ = get_system(a.system)
    given = {"jump": a.jump, "step_length": a.step_length, "speed": a.speed}
    opts = GaitOptions(**{k: v for k, v in given.items() if v is not None})
    if a.free_period:
        opts = GaitOptions(jump=opts.jump, step_length=opts.step_length, speed=None)
    if opts.step_length >= 2 * sys_.l:
        raise UserError(f"--step-length must be below the leg span {2 * sys_.l:g} m")
    try:
        os.makedirs(a.out, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create --out directory {a.out!r}: {exc.strerror}") from None
    try:
        goal = goal_cycle(sys_, opts, VerifierOptions(), seed=a.seed, verifier=a.verifier)
    except RuntimeError as exc:
        raise UserError(f"{exc} (try another --step-length or --speed)") from None
    cycle, sol, rho, info = goal.cycle, goal.funnel, goal.rho, goal.info
    funnel = {"core": info["funnel"], "basin": info["basin"]}
    seg = cycle.trajectory.segments[0]
    arrays = dict(t=seg.t, x=seg.x, u=seg.u, grid_t=sol.t, S=sol.S, K=sol.K, rho=rho,
                  core_S=goal.core[0], core_rho=np.full(len(sol.t), goal.core[1]))
    tmp = os.path.join(a.out, ".limit_cycle.npz.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, os.path.join(a.out, "limit_cycle.npz"))
    summary = dict(cycle.summary(), system=sys_.name, riccati=info["riccati"], funnel=funnel)
    _atomic_json(os.path.join(a.out, "limit_cycle.json"), summary)
    from .plots import plot_cycle
    plot_cycle(sys_, sol, rho, os.path.join(a.out, "limit_cycle.png"), title=
               f"{sys_.name} limit cycle: period {cycle.period:.3f} s, step {cycle.step_length:.2f} m, "
               f"speed {cycle.speed:.2f} m/s; shaded: the basin (rollouts into the core)")
    print(json.dumps(summary))
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        a = _parser().parse_args(argv)
        return {"build": cmd_build, "evaluate": cmd_evaluate, "simulate": cmd_simulate,
                "plot": cmd_plot, "limit-cycle": cmd_limit_cycle}[a.command](a)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
