"""`kbjax generate`: the identification data set (see `kbjax.dataset` for the distribution)."""

import sys
import time

from ._names import SYSTEM_NAMES
from ._types import nonnegative_int, positive_float, positive_int


def add_parser(sub):
    p = sub.add_parser(
        "generate",
        help="generate the identification data set (RK4 rollouts from random states and inputs)",
        description="Simulate N random trajectories of STEPS RK4 steps with per-trajectory slip "
        "parameters and save them as .npz (arrays x (N, STEPS+1, n_x), u (N, STEPS, m), one array "
        "per parameter, dt, seed, system and the sampling bounds).",
    )
    p.add_argument("--n", type=positive_int, default=50_000, help="number of trajectories (default 50000)")
    p.add_argument("--steps", type=positive_int, default=40, help="steps per trajectory (default 40)")
    p.add_argument("--dt", type=positive_float, default=0.05, help="sampling time in s (default 0.05)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default 0)")
    p.add_argument("--system", choices=SYSTEM_NAMES, default="tractor_trailer", help="system to simulate")
    p.add_argument("--chunk", type=positive_int, default=10_000, help="trajectories per batch (bounds memory)")
    p.add_argument("--out", required=True, help="output .npz file")
    p.set_defaults(run=run)


def run(args):
    from ..dataset import generate_dataset, save_dataset
    from ..io import check_writable
    from ..systems import get_system

    check_writable(args.out)
    start = time.perf_counter()
    data = generate_dataset(get_system(args.system), args.n, args.steps, args.dt, args.seed,
                            chunk=args.chunk, progress=sys.stderr.isatty())
    save_dataset(args.out, data)
    print(f"wrote {args.out}: {args.n} trajectories x {args.steps} steps, dt={args.dt} s, seed={args.seed} "
          f"({time.perf_counter() - start:.1f} s)")
