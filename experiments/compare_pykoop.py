"""A peer baseline: pykoop's bilinear EDMD beside the shipped KBM on the tractor-trailer.

    python experiments/compare_pykoop.py [--n-train 5000] [--n-test 200] [--steps 20]

pykoop (`pip install -e ".[compare]"`) fits `KoopmanPipeline` with a `PolynomialLiftingFn`
(order 2) and a `BilinearInputLiftingFn`, regressor `Edmd`, on the first `--n-train`
trajectories of the identification data of `kbjax reproduce` (seed 0, 40 steps; trajectory i
depends only on (seed, i), so these are the KBM's own first training trajectories). Two
liftings are fitted:

- `poly2`: the order-2 polynomial of the six states;
- `poly2+trig`: the same on the states augmented with cos/sin of theta0, theta1 and the hitch
  angle theta0 - theta1 (appended as extra state columns before the pipeline; pykoop predicts
  them as states, the errors are read from the original six).

Both predict open loop (`predict_trajectory`, re-lifting at each step) the `--n-test` fresh
test trajectories of Table II (seed 1, per-trajectory plant parameters), as does the shipped
KBM; the errors are Table II's: the mean over trajectories and steps 1..S of the tractor and
trailer position errors (m) and the heading errors (rad), in units of 1e-4, computed here with
numpy from the predicted states. Prints one JSON object.
"""

import argparse
import json
import sys
import time

import numpy as np

TRAIN_SEED, TEST_SEED, TRAIN_STEPS, DT = 0, 1, 40, 0.05
SCALE = 1e4


def _pykoop():
    try:
        import pykoop
    except ImportError:
        sys.exit("compare_pykoop: pykoop is not installed; install the optional extra: pip install -e \".[compare]\"")
    return pykoop


def trailer_position(system, x):
    """Trailer position `(..., 2)` of states `x: (..., 6)` (eq. 2), in numpy."""
    th0, th1 = x[..., 2], x[..., 3]
    x1 = x[..., 0] - system.lH * np.cos(th0) - system.l1 * np.cos(th1)
    y1 = x[..., 1] - system.lH * np.sin(th0) - system.l1 * np.sin(th1)
    return np.stack([x1, y1], axis=-1)


def errors(system, x_true, x_pred, trailer_pred=None):
    """Table II's mean errors (1e-4 m / rad) of predicted states `(M, S+1, 6)` on steps 1..S;
    the trailer's predicted position `(M, S+1, 2)` is `trailer_pred` if given (the KBM predicts
    it as an output, as Table II reads it), else eq. 2 of the predicted state."""
    t, p = x_true[:, 1:], x_pred[:, 1:]
    trailer = trailer_position(system, x_pred) if trailer_pred is None else trailer_pred
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    return {
        "e_x0y0": float(SCALE * np.linalg.norm(p[..., :2] - t[..., :2], axis=-1).mean()),
        "e_x1y1": float(SCALE * np.linalg.norm(trailer[:, 1:] - trailer_position(system, t), axis=-1).mean()),
        "e_theta0": float(SCALE * np.abs(wrap(p[..., 2] - t[..., 2])).mean()),
        "e_theta1": float(SCALE * np.abs(wrap(p[..., 3] - t[..., 3])).mean()),
    }


def augment(x, trig):
    """States `(..., 6)`, with cos/sin of theta0, theta1, theta0 - theta1 appended if `trig`."""
    if not trig:
        return x
    angles = np.stack([x[..., 2], x[..., 3], x[..., 2] - x[..., 3]], axis=-1)
    return np.concatenate([x, np.cos(angles), np.sin(angles)], axis=-1)


def episodes_matrix(x, u, trig):
    """pykoop's data matrix with an episode feature: rows `[episode, state, input]`, one per
    sample `k = 0..S` of each trajectory (the last row repeats the last input, unused)."""
    k, s1 = x.shape[:2]
    u_full = np.concatenate([u, u[:, -1:]], axis=1)
    episode = np.repeat(np.arange(k, dtype=float), s1)[:, None]
    states = augment(x, trig).reshape(k * s1, -1)
    return np.hstack([episode, states, u_full.reshape(k * s1, -1)])


def fit_pykoop(pykoop, x, u, trig):
    pipeline = pykoop.KoopmanPipeline(
        lifting_functions=[("pl", pykoop.PolynomialLiftingFn(order=2)), ("bi", pykoop.BilinearInputLiftingFn())],
        regressor=pykoop.Edmd(),
    )
    start = time.perf_counter()
    pipeline.fit(episodes_matrix(x, u, trig), n_inputs=u.shape[-1], episode_feature=True)
    return pipeline, time.perf_counter() - start


def predict_pykoop(pipeline, x0, u, trig):
    """Predicted states `(M, S+1, 6)` from `x0: (M, 6)` under `u: (M, S, 2)`."""
    m, s = u.shape[:2]
    episode = np.arange(m, dtype=float)
    x0_matrix = np.hstack([episode[:, None], augment(x0, trig)])
    # pykoop returns as many rows as inputs, the first being x0: one more (unused) input row
    # gives the S predicted steps.
    u_full = np.concatenate([u, u[:, -1:]], axis=1)
    u_matrix = np.hstack([np.repeat(episode, s + 1)[:, None], u_full.reshape(m * (s + 1), -1)])
    pred = pipeline.predict_trajectory(x0_matrix, u_matrix, episode_feature=True)
    return pred[:, 1:].reshape(m, s + 1, -1)[..., : x0.shape[-1]]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n-train", type=int, default=5000, help="training trajectories (default 5000)")
    parser.add_argument("--n-test", type=int, default=200, help="test trajectories (default 200)")
    parser.add_argument("--steps", type=int, default=20, help="open-loop steps (default 20)")
    args = parser.parse_args(argv)
    pykoop = _pykoop()

    import jax

    from kbjax.checkpoint import load_model
    from kbjax.dataset import generate_dataset
    from kbjax.shipped import shipped_model_path
    from kbjax.systems import TractorTrailer

    system = TractorTrailer()
    train = generate_dataset(system, args.n_train, TRAIN_STEPS, DT, TRAIN_SEED)
    test = generate_dataset(system, args.n_test, args.steps, DT, TEST_SEED)
    kbm, _ = load_model(shipped_model_path())
    start = time.perf_counter()
    y_kbm = np.asarray(jax.jit(jax.vmap(kbm.predict))(test.x[:, 0], test.u))
    kbm_s = time.perf_counter() - start
    names = list(system.output_names)
    x_kbm = y_kbm[..., [names.index(n) for n in system.state_names]]
    out = {"protocol": {"n_train": args.n_train, "train_steps": TRAIN_STEPS, "n_test": args.n_test,
                        "steps": args.steps, "train_seed": TRAIN_SEED, "test_seed": TEST_SEED,
                        "units": "1e-4 m / 1e-4 rad, mean over test trajectories and steps 1..S"},
           "KBM (shipped)": {**errors(system, test.x, x_kbm, y_kbm[..., [names.index("x1"), names.index("y1")]]),
                             "predict_s": kbm_s}}
    for label, trig in (("pykoop poly2", False), ("pykoop poly2+trig", True)):
        pipeline, fit_s = fit_pykoop(pykoop, train.x, train.u, trig)
        start = time.perf_counter()
        row = {"fit_s": fit_s, "lifted_states": int(pipeline.n_states_out_)}
        try:
            x_pred = predict_pykoop(pipeline, test.x[:, 0], test.u, trig)
        except ValueError as error:  # sklearn's check on the re-lifted state: the prediction diverged
            out[label] = row | {"diverged": str(error)}
            continue
        out[label] = errors(system, test.x, x_pred) | row | {"predict_s": time.perf_counter() - start}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
