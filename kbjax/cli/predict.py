"""`kbjax predict`: open-loop predictions of a model from initial states and input sequences."""

from ..errors import DataFileError

PREDICTORS = ("kbm", "lkbm", "nm", "llnm")


def add_parser(sub):
    p = sub.add_parser(
        "predict",
        help="predict outputs open-loop from initial states and input sequences",
        description="Read x0 (M, n_x) and u (M, S, m) from an .npz file, predict each trajectory's "
        "outputs from x0 under u with the chosen model (kbm, lkbm: the identified model of the "
        "checkpoint; nm, llnm: the nominal model with the checkpoint's system and dt), and write "
        "y (M, S+1, n_y) to an .npz file.",
    )
    p.add_argument("--model", required=True, help="checkpoint directory written by `kbjax identify`")
    p.add_argument("--predictor", choices=PREDICTORS, default="kbm", help="model to predict with (default kbm)")
    p.add_argument("--inputs", required=True, help=".npz file with arrays x0 (M, n_x) and u (M, S, m)")
    p.add_argument("--out", required=True, help="output .npz file (array y)")
    p.set_defaults(run=run)


def read_inputs(path, system):
    """`x0: (M, n_x)`, `u: (M, S, m)` from the .npz file `path`; `DataFileError` if unusable."""
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files if k in ("x0", "u")}
    except FileNotFoundError:
        raise DataFileError(f"inputs file {str(path)!r} does not exist") from None
    except Exception as err:  # zipfile/pickle/OS errors: a corrupt or foreign file
        raise DataFileError(f"inputs file {str(path)!r} is not a readable .npz file ({err})") from None
    missing = [k for k in ("x0", "u") if k not in arrays]
    if missing:
        raise DataFileError(f"inputs file {str(path)!r} is missing arrays {missing}")
    x0, u = arrays["x0"], arrays["u"]
    n_x, m = system.n_x, system.n_u
    if not (np.issubdtype(x0.dtype, np.number) and np.issubdtype(u.dtype, np.number)):
        raise DataFileError(f"inputs file {str(path)!r}: x0 and u must be numeric, got {x0.dtype} and {u.dtype}")
    if x0.ndim != 2 or x0.shape[1] != n_x or x0.shape[0] == 0:
        raise DataFileError(f"inputs file {str(path)!r}: x0 must have shape (M >= 1, {n_x}), got {x0.shape}")
    if u.ndim != 3 or u.shape[0] != x0.shape[0] or u.shape[1] == 0 or u.shape[2] != m:
        raise DataFileError(f"inputs file {str(path)!r}: u must have shape ({x0.shape[0]}, S >= 1, {m}), "
                            f"got {u.shape}")
    for name, a in (("x0", x0), ("u", u)):
        if not np.all(np.isfinite(a)):
            raise DataFileError(f"inputs file {str(path)!r}: {name} contains NaN/inf")
    return x0.astype(np.float64), u.astype(np.float64)


def build_predictor(name, kbm):
    """The model called `name` (one of `PREDICTORS`) for the identified model `kbm`."""
    from ..models import LKBM, LLNM, NM

    nm = NM(kbm.lifting.system, kbm.dt)
    return {"kbm": kbm, "lkbm": LKBM(kbm), "nm": nm, "llnm": LLNM(nm)}[name]


def run(args):
    from ..checkpoint import load_model
    from ..io import check_writable, save_npz
    from ..openloop import predict_batch

    check_writable(args.out)
    kbm, _ = load_model(args.model)
    x0, u = read_inputs(args.inputs, kbm.lifting.system)
    y = predict_batch(build_predictor(args.predictor, kbm), x0, u)
    save_npz(args.out, y=y)
    print(f"wrote {args.out}: y {y.shape} ({args.predictor})")
