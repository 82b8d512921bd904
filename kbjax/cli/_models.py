"""What the closed-loop commands share: the controllers that need a KBM, and loading it."""

# `--controller` values that run on an identified KBM (and so need `--model`).
KBM_CONTROLLERS = ("kbmpc", "kbmpc-adaptive")


def load_tractor_kbm(path, dt):
    """The tractor-trailer KBM of the checkpoint `path`, checked to be sampled every `dt` s (the
    reference's)."""
    from ..checkpoint import load_model
    from ..errors import InvalidInputError
    from ..systems import TractorTrailer

    model, _ = load_model(path, TractorTrailer())
    if abs(model.dt - dt) > 1e-12:
        raise InvalidInputError(f"the model's dt {model.dt} s differs from the reference's {dt} s")
    return model
