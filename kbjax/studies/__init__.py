"""The paper's studies, their reports and every figure, apart from the library they use.

Each study runs the library's public API (`kbjax.evaluation`, `kbjax.closed_loop`,
`kbjax.mpc`, `kbjax.montecarlo`, ...) and writes Markdown and JSON reports; no library module
imports from here.

- `openloop`: the open-loop prediction study (Table II, Fig. 2) and the model error vs rho;
- `tracking`: the closed-loop tracking study (Table III, Fig. 3-4);
- `adaptation`: K-BMPC against adaptive K-BMPC, NMPC, LMPC and the oracle over seeded plants;
- `robustness`: K-BMPC, LMPC and NMPC under noise, delay, dead zone, pose error and slip;
- `montecarlo_study`: a Monte Carlo run's summary, Markdown report and figures;
- `systems`: the open-loop and closed-loop study of the planar quadrotor and the cart-pole;
- `reproduce`: the whole paper in one call (`kbjax reproduce`);
- `report`: the Markdown table helpers and the versions footer every report shares;
- `figures`: every matplotlib figure (the studies', a closed-loop run's, a reference's).
"""

__all__: list[str] = []  # the studies are the submodules, imported by name
