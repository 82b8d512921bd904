"""`kbjax predict`: open-loop predictions of a model from initial states and input sequences."""

import argparse

from ..errors import DataFileError, InvalidInputError
from ._models import add_allow_import_option, load_checkpoint
from ._output import emit

PREDICTORS = ("kbm", "lkbm", "nm", "llnm")


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "predict",
        help="predict outputs open-loop from initial states and input sequences",
        description="Read x0 (M, n_x) and u (M, S, m) from an .npz file, predict each trajectory's "
        "outputs from x0 under u with the chosen model (kbm, lkbm: the identified model of the "
        "checkpoint; nm, llnm: the nominal model with the checkpoint's system and dt), and write "
        "y (M, S+1, n_y) to an .npz file.",
    )
    p.add_argument("--model", required=True, help="checkpoint directory written by `kbjax identify`")
    add_allow_import_option(p)
    p.add_argument("--predictor", choices=PREDICTORS, default="kbm", help="model to predict with (default kbm)")
    p.add_argument("--inputs", required=True, help=".npz file with arrays x0 (M, n_x) and u (M, S, m)")
    p.add_argument("--out", required=True, help="output .npz file (array y)")
    p.set_defaults(run=run)


def read_inputs(path, system):
    """`x0: (M, n_x)`, `u: (M, S, m)` from the .npz file `path`; `DataFileError` if unusable
    (missing, not of these shapes, not real numbers, NaN/inf)."""
    from ..io import load_npz
    from ..validation import check_array, check_finite

    arrays = load_npz(path, "inputs file")
    missing = [k for k in ("x0", "u") if k not in arrays]
    if missing:
        raise DataFileError(f"inputs file {str(path)!r} is missing arrays {missing}")
    n_x, m = system.n_x, system.n_u
    try:
        x0 = check_array("x0", arrays["x0"], (None, n_x), finite=False)
        u = check_array("u", arrays["u"], (len(x0), None, m), finite=False)
        if len(x0) == 0:
            raise InvalidInputError(f"x0 must have shape (M >= 1, {n_x}), got {x0.shape}")
        if u.shape[1] == 0:
            raise InvalidInputError(f"u must have shape ({len(x0)}, S >= 1, {m}), got {u.shape}")
        check_finite("x0", x0, ("trajectory", "component"))
        check_finite("u", u, ("trajectory", "step", "component"))
    except InvalidInputError as err:
        raise DataFileError(f"inputs file {str(path)!r}: {err}") from None
    return x0, u


def build_predictor(name, kbm):
    """The model called `name` (one of `PREDICTORS`) for the identified model `kbm`."""
    from ..models import LKBM, LLNM, NM

    nm = NM(kbm.lifting.system, kbm.dt)
    return {"kbm": kbm, "lkbm": LKBM(kbm), "nm": nm, "llnm": LLNM(nm)}[name]


def run(args: argparse.Namespace) -> None:
    from ..evaluation import predict_batch
    from ..io import check_writable, save_npz

    check_writable(args.out)
    kbm, _ = load_checkpoint(args)
    x0, u = read_inputs(args.inputs, kbm.lifting.system)
    y = predict_batch(build_predictor(args.predictor, kbm), x0, u)
    save_npz(args.out, y=y)
    emit(args, f"wrote {args.out}: y {y.shape} ({args.predictor})",
         {"out": args.out, "predictor": args.predictor, "y_shape": list(y.shape)})
