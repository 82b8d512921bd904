"""What the closed-loop commands share: the controllers that need a KBM, and the system, KBM and
reference of a run (`--system`, else the system `--model`'s checkpoint records, else the
tractor-trailer)."""

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..models import KBM
    from ..planning import Reference
    from ..systems.base import ControlAffineSystem

# `--controller` values that run on an identified KBM (and so need `--model`).
KBM_CONTROLLERS = ("kbmpc", "kbmpc-adaptive")


def load_run(spec: str | None, model_path: str | None,
             reference_path: str) -> tuple["ControlAffineSystem", "KBM | None", "Reference"]:
    """`(system, kbm, reference)` of a closed-loop command. The system is `--system` `spec`
    (`_systems.resolve_system`) if given, else the one the checkpoint `model_path` records, else
    the tractor-trailer; `kbm` is the checkpoint's KBM (`None` without `model_path`; with both,
    the checkpoint must be of `spec`'s system), its system the one returned; the reference is
    checked against the system's outputs and the KBM's sampling time."""
    from ..checkpoint import load_model
    from ..errors import InvalidInputError
    from ..planning import load_reference
    from ..systems import TractorTrailer
    from ._systems import import_from_cwd, resolve_system

    import_from_cwd()  # a checkpoint of a user's system names the class to import
    nominal = None if spec is None else resolve_system(spec)
    kbm = None if model_path is None else load_model(model_path, nominal)[0]
    system = kbm.lifting.system if kbm is not None else TractorTrailer() if nominal is None else nominal
    reference = load_reference(reference_path, system=system)
    if kbm is not None and abs(kbm.dt - reference.dt) > 1e-12:
        raise InvalidInputError(f"the model's dt {kbm.dt} s differs from the reference's {reference.dt} s")
    return system, kbm, reference
