"""`kbjax montecarlo`: randomized closed-loop episodes of K-BMPC, adaptive K-BMPC or LMPC (`kbjax.montecarlo`)."""

import argparse
import json
import sys
from pathlib import Path

from ..errors import InvalidInputError, RunFailedError
from ..progress import Progress, add_quiet_option
from ..resources import MAX_HORIZON
from ..shipped import shipped_model_path
from ._config import CONFIG_HELP, command_horizon, command_mpc_config, read_config
from ._models import KBM_CONTROLLERS, load_run
from ._output import emit
from ._systems import SYSTEM_HELP, system_spec
from ._types import (
    MOVES_HELP,
    UsageError,
    add_relift_option,
    check_relift,
    horizon,
    moves,
    nonnegative_float,
    nonnegative_int,
    positive_float,
    positive_int,
)


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "montecarlo",
        help="run many randomized closed-loop episodes of K-BMPC, adaptive K-BMPC or LMPC and summarize them",
        description="Track a reference (written by `kbjax plan`, or any file of the system's outputs) in many "
        "episodes, each with its own plant parameters (the tractor-trailer's slip mu, kappa; any other system's "
        "from its training_param_ranges()), initial pose offset (the tractor-trailer) and measurement noise "
        "(seeded per episode), and write summary.json, summary.md (mean, p5, p50, p95 of each error, success rate, "
        "QP failures), episodes.npz (per-episode results) and, for the tractor-trailer, histograms.png, "
        "trajectories.png, metrics.png into --out. The jax "
        "backend runs the episodes batched in one compiled scan over every local device (and every "
        "process of a jax.distributed run); the osqp backend runs them one after another with the "
        "controller of `kbjax track`, its QPs solved by OSQP (the only backend for kbmpc-adaptive, whose "
        "model changes at every step). A study in which every step's QP failed writes its files and then "
        "exits with an error.",
    )
    p.add_argument("--reference", required=True, help="reference .npz: written by `kbjax plan`, or any with y (T, n_y) "
                   "of the system's outputs and t or dt, optionally x0 (see kbjax.planning.load_reference)")
    p.add_argument("--system", type=system_spec, metavar="NAME|module:Class",
                   help=f"the plant and nominal model: {SYSTEM_HELP} (default: the system --model's checkpoint "
                   "records, else tractor_trailer)")
    p.add_argument("--controller", required=True, choices=("kbmpc", "kbmpc-adaptive", "lmpc"),
                   help="kbmpc: the identified KBM (needs --model); kbmpc-adaptive: K-BMPC with a parametric "
                   "KBM family over the model's lifting at an online estimate of mu, kappa, as in `kbjax track` "
                   "(needs --model and --backend osqp); lmpc: the nominal model")
    p.add_argument("--model", help="checkpoint directory of the KBM (written by `kbjax identify`)")
    p.add_argument("--family-n", type=positive_int, default=5000,
                   help="kbmpc-adaptive: trajectories its parametric family is identified on (default 5000)")
    p.add_argument("--episodes", type=positive_int, default=1000,
                   help="number of episodes (default 1000; a study whose results would not fit in the available "
                   "memory is refused)")
    p.add_argument("--backend", choices=("jax", "osqp"), default="jax", help="QP backend (default jax)")
    p.add_argument("--horizon", type=horizon,
                   help=f"prediction horizon N_p of the controller in steps (default: --config's, else 20, the "
                   f"paper's; at most {MAX_HORIZON}; past the reference's end its windows repeat its last sample)")
    p.add_argument("--moves", type=moves, help=MOVES_HELP)
    p.add_argument("--config", metavar="FILE.json", help=CONFIG_HELP)
    add_relift_option(p)
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the randomization (default 0)")
    p.add_argument("--out", required=True, help="output directory (created if missing; locked while the run goes: "
                   "another kbjax command on it is refused, exit status 1; a file there that this command "
                   "did not write is not replaced, exit status 1)")
    p.add_argument("--steps", type=positive_int, help="run only the first STEPS steps of the reference")
    p.add_argument("--mu-range", type=positive_float, nargs=2, metavar=("LOW", "HIGH"),
                   help="tractor-trailer: plant's mu ~ U[LOW, HIGH] (default 0.97 0.99)")
    p.add_argument("--kappa-range", type=positive_float, nargs=2, metavar=("LOW", "HIGH"),
                   help="tractor-trailer: plant's kappa ~ U[LOW, HIGH] (default 0.92 0.96)")
    p.add_argument("--position-offset", type=nonnegative_float, default=0.1,
                   help="tractor-trailer: initial x0, y0 offsets ~ U[-a, a] m (default 0.1)")
    p.add_argument("--heading-offset", type=nonnegative_float, default=0.02,
                   help="tractor-trailer: initial theta0, theta1 offsets ~ U[-a, a] rad (default 0.02)")
    p.add_argument("--noise-std", type=nonnegative_float, nargs="+", metavar="STD",
                   help="measurement noise std of each state (the tractor-trailer's x0 y0 theta0 theta1 tan_phi v; "
                   "default: none)")
    p.add_argument("--position-tol", type=positive_float, default=0.3,
                   help="tractor-trailer: success: final tractor and trailer positions within this (m, default 0.3)")
    p.add_argument("--heading-tol", type=positive_float, default=0.1,
                   help="tractor-trailer: success: final headings within this (rad, default 0.1)")
    p.add_argument("--output-tol", type=positive_float, default=0.1,
                   help="any other system: success: the final output error's norm (over all outputs, in their own "
                   "units) within this (default 0.1)")
    p.add_argument("--precision", choices=("float64", "float32"), default="float64",
                   help="jax, kbmpc: the batched controller's arithmetic (the plant and the lifting stay "
                   "float64); float32 is about twice as fast on CPU, its agreement with float64 and OSQP is "
                   "measured by experiments/bench_montecarlo.py --agreement (default float64)")
    p.add_argument("--chunk", type=positive_int,
                   help="episodes per chunk, the unit an interrupted run keeps in OUT/partial: jax, per device "
                   "per compiled call (default 64); osqp (default 8)")
    p.add_argument("--segment", type=positive_int, default=100, help="jax: samples per compiled scan")
    p.add_argument("--no-plots", action="store_true", help="write no figures")
    p.add_argument("--resume", action="store_true",
                   help="continue the interrupted run in --out (its finished chunks, OUT/partial): the same "
                   "results as an uninterrupted run; refused if the options say another run")
    p.add_argument("--coordinator", metavar="HOST:PORT",
                   help="jax: join a multi-process run (jax.distributed) with this coordinator")
    p.add_argument("--num-processes", type=positive_int, help="with --coordinator: number of processes")
    p.add_argument("--process-id", type=nonnegative_int, help="with --coordinator: this process's index")
    p.add_argument("--local-processes", type=positive_int, default=1, metavar="N",
                   help="jax: run as N processes on this machine (a jax.distributed run on localhost, "
                   "this one the first; one per CPU core uses every core: one XLA CPU process keeps "
                   "about one core busy with this loop; default 1)")
    add_quiet_option(p)
    p.set_defaults(run=run)


def _check_args(args):
    from ..io import check_writable

    if args.controller in KBM_CONTROLLERS and args.model is None:
        raise UsageError(f"--controller {args.controller} needs --model CKPT_DIR "
                         f"(e.g. the shipped model {shipped_model_path()})")
    if args.controller not in KBM_CONTROLLERS and args.model is not None:
        raise UsageError(f"--model applies to --controller kbmpc and kbmpc-adaptive only, not {args.controller}")
    if args.controller == "kbmpc-adaptive" and args.backend != "osqp":
        raise UsageError("--controller kbmpc-adaptive runs with --backend osqp only "
                         "(the batched jax loop takes a fixed model)")
    distributed = (args.coordinator, args.num_processes, args.process_id)
    if any(a is not None for a in distributed) and not all(a is not None for a in distributed):
        raise UsageError("--coordinator, --num-processes and --process-id go together")
    if args.coordinator is not None and args.backend != "jax":
        raise UsageError("--coordinator needs --backend jax")
    if args.precision == "float32" and (args.backend != "jax" or args.controller != "kbmpc"):
        raise UsageError("--precision float32 applies to --controller kbmpc with --backend jax "
                         "(the OSQP controllers and LMPC run in float64)")
    args.tuning = {} if args.config is None else read_config(args.config)
    check_relift(args.relift, command_horizon(args), args.controller == "kbmpc", args.precision)
    if args.local_processes > 1 and (args.backend != "jax" or args.coordinator is not None):
        raise UsageError("--local-processes needs --backend jax and no --coordinator")
    if args.process_id is not None and args.process_id >= args.num_processes:
        raise UsageError(f"--process-id must be below --num-processes {args.num_processes}")
    for name in ("mu_range", "kappa_range"):
        low, high = getattr(args, name) or (None, None)
        if low is not None and low > high:
            raise UsageError(f"--{name.replace('_', '-')}: LOW must not exceed HIGH, got {low} {high}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InvalidInputError(f"--out {args.out!r} exists and is not a directory")
    check_writable(out / "summary.json" if out.is_dir() else out)


def run(args: argparse.Namespace) -> None:
    _check_args(args)
    if args.process_id not in (None, 0):  # a worker: process 0 holds --out and writes it
        _run(args)
        return
    from ..studies.montecarlo_study import study_files
    from ._out_folder import OutputFolder

    with OutputFolder(args.out, "montecarlo", study_files(plot=not args.no_plots)) as folder:
        if args.local_processes > 1:
            from ._workers import local_workers, without_option

            cmd = [sys.executable, "-m", "kbjax"] + without_option(args.argv, "--local-processes")
            with local_workers(cmd, args.local_processes) as coordinator:
                args.coordinator, args.num_processes, args.process_id = coordinator, args.local_processes, 0
                _run(args, folder)
        else:
            _run(args, folder)


def _run(args, folder=None):
    """The run; process 0 (`folder`, the locked `--out`) writes the outputs."""
    if args.coordinator is not None:
        from ..montecarlo import init_distributed

        init_distributed(args.coordinator, args.num_processes, args.process_id)
    import jax

    from ..montecarlo import Track, run
    from ..montecarlo.partial import PartialRun
    from ..mpc import OSQPBackend, kbmpc, lmpc
    from ..studies.montecarlo_study import write_study

    system, model, ref = load_run(args.system, args.model, args.reference)
    randomization = _randomization(args, system)
    config = command_mpc_config(args, system)
    qp = OSQPBackend if args.backend == "osqp" else None  # the batched engine has its own solver
    if args.controller == "kbmpc":
        controller = kbmpc(model, config, relift=args.relift, qp_backend=qp)
    elif args.controller == "kbmpc-adaptive":
        from ..mpc.adaptive import kbmpc_adaptive
        from ..parametric import build_family

        family, _ = build_family(model.lifting, ref.dt, n=args.family_n, progress=not args.quiet)
        controller = kbmpc_adaptive(family, config, qp_backend=qp)
    else:
        controller = lmpc(system, ref.dt, config, qp_backend=qp)
    steps = len(ref.y) - 1 if args.steps is None else args.steps
    if steps > len(ref.y) - 1:
        raise InvalidInputError(f"--steps must be at most {len(ref.y) - 1} for this reference, got {steps}")
    main = jax.process_index() == 0
    partial = PartialRun(Path(args.out) / "partial", _description(args, steps, randomization), args.resume,
                         writer=main)
    bar = Progress(args.episodes * steps, f"{args.controller} ({args.backend})", "step", main and not args.quiet)
    timings = args.timings
    timings.mark("startup")
    try:
        mc = run(controller, Track.of(ref, steps, args.position_tol, args.heading_tol, args.output_tol), args.episodes,
                 args.seed,
                 randomization, _engine(args), bar.update, partial)
    except KeyboardInterrupt as err:  # reported by `kbjax.cli.main`, with this note
        bar.close()
        if main:
            err.add_note(f"{partial.episodes_kept()} of {args.episodes} episodes kept in {partial.directory}, "
                         "continue with --resume")
        raise
    bar.close()
    timings.mark("preparing")
    timings.carve("preparing", compiling=mc.result.compile_s, stepping=mc.result.wall_s - mc.result.compile_s)
    if not main:
        return
    mc.info.update(reference=str(args.reference), scenario=ref.scenario, model=args.model, horizon=controller.horizon,
                   moves=controller.n_moves, prediction=controller.prediction)
    if args.controller == "kbmpc-adaptive":
        mc.info["family_n"] = args.family_n
    folder.writing()
    s = write_study(mc, args.out, walls=ref.walls, plot=not args.no_plots, timings=timings)
    folder.written()
    partial.remove()
    if s["qp_failures"] == s["episodes"] * s["steps"]:
        raise RunFailedError(f"every step of the {s['episodes']} episodes ended in a failed QP; wrote {args.out} "
                             "with the failures recorded")
    m = s["metrics"]
    errors = (f"e_x0y0 {m['e_x0y0']['mean']:.4f} m (p95 {m['e_x0y0']['p95']:.4f}), e_x1y1 {m['e_x1y1']['mean']:.4f} m"
              if "e_x0y0" in m else f"mean_e_output {m['mean_e_output']['mean']:.4f} (p95 "
              f"{m['mean_e_output']['p95']:.4f}), final_e_output {m['final_e_output']['mean']:.4f}")
    emit(args, f"wrote {args.out}: {args.controller} ({args.backend}) on {ref.scenario}, {s['episodes']} episodes x "
         f"{s['steps']} steps: success {100 * s['success_rate']:.1f} %, {errors}, {s['qp_failures']} QP failures, "
         f"{s['episode_steps_per_second']:.0f} episode-steps/s stepping; {timings.line()}", {"out": args.out, **s})


def _randomization(args, system):
    """The episodes' `Randomization` of the options, checked against `system`: `--mu-range` and
    `--kappa-range` need its parameters of those names, `--noise-std` one value per state."""
    from ..montecarlo import Randomization

    ranges = {}
    for name in ("mu", "kappa"):
        given = getattr(args, f"{name}_range")
        if given is not None and name not in system.param_names:
            raise UsageError(f"--{name}-range: system {system.name!r} has no parameter {name} "
                             f"(its parameters: {', '.join(system.param_names)})")
        if given is not None:
            ranges[f"{name}_range"] = tuple(given)
    if args.noise_std is not None and len(args.noise_std) != system.n_x:
        raise UsageError(f"--noise-std takes one value per state of {system.name!r} ({system.n_x}: "
                         f"{' '.join(system.state_names)}), got {len(args.noise_std)}")
    return Randomization(**ranges, position_offset=args.position_offset, heading_offset=args.heading_offset,
                         noise_std=None if args.noise_std is None else tuple(args.noise_std))


def _engine(args):
    """The engine of `--backend` with the options that apply to it."""
    from ..montecarlo import Batched, Sequential

    if args.backend == "jax":  # by default the episodes are shared out over the processes
        processes = args.num_processes or args.local_processes
        chunk = args.chunk or min(Batched.chunk, -(-args.episodes // processes))
        return Batched(chunk, args.segment, precision=args.precision)
    return Sequential(args.chunk or Sequential.chunk)


def _description(args, steps, randomization):
    """What the run is, for `partial/run.json`: every option its episodes' results depend on."""
    import jax

    from ..io import file_digest

    model = None if args.model is None else json.loads((Path(args.model) / "kbjax.json").read_text()).get("sha256")
    return {"command": "montecarlo", "reference": file_digest(args.reference), "model": model,
            "controller": args.controller, "backend": args.backend, "seed": args.seed,
            "randomization": randomization.as_dict(), "episodes": args.episodes, "steps": steps,
            "chunk": _engine(args).chunk, "segment": args.segment, "precision": args.precision,
            "horizon": command_horizon(args), "moves": "auto" if args.moves is None else args.moves,
            "relift": args.relift, "devices": jax.device_count(),
            "family_n": args.family_n if args.controller == "kbmpc-adaptive" else None,
            **({} if args.system is None else {"system": args.system}),
            **({} if args.config is None else {"config": args.tuning})}
