"""The paper's published numbers (Tables I and II of ``rl-cvar-barrier-functions.tex``).

Values are (mean, std) over the paper's 10 evaluation runs of 50 episodes: SR and CR in %,
Avg. Ret. unitless, Traj. Time in s, Min. Dist. in m. The paper's two figures (SR versus crowd
density for the unicycle, the CVaR runtime) are images without published values, so reports show
them beside ours only as the paper's text describes them.
"""

from __future__ import annotations

TABLE_I_METRICS = ("success_rate", "collision_rate", "avg_return", "traj_time", "min_dist")
TABLE_II_METRICS = ("success_rate", "avg_return", "traj_time", "min_dist")


def _rows(text: str) -> dict[str, dict[str, tuple[float, float]]]:
    rows = {}
    for line in text.strip().splitlines():
        name, *numbers = line.split()
        values = [float(x) for x in numbers]
        metrics = TABLE_I_METRICS if len(values) == 10 else TABLE_II_METRICS
        rows[name] = {m: (values[2 * i], values[2 * i + 1]) for i, m in enumerate(metrics)}
    return rows


# Table I, 20 pedestrians. Row keys are the reproduction's row names (marl_crowd.reproduction.experiment.ROWS).
TABLE_I: dict[str, dict[str, dict[str, tuple[float, float]]]] = {
    "single_integrator": _rows("""
orca                 50.2 3.8 49.8 3.8 1.31 0.16 6.26 0.08 0.22 0.04
cbf_qp               67.0 5.3 33.0 5.3 2.04 0.22 7.50 0.11 0.25 0.02
cvar_bf_qp           67.6 4.5 32.4 4.5 2.09 0.19 7.66 0.12 0.28 0.03
adaptive_cvar_bf     67.6 4.8 32.4 4.8 2.08 0.20 7.65 0.10 0.26 0.03
ppo                  62.8 4.3 37.2 4.3 1.94 0.19 8.30 0.29 0.46 0.03
crowdnav_cv          70.0 3.8 30.0 3.8 1.47 0.15 8.22 0.24 0.30 0.03
crowdnav_inferred    62.6 4.1 37.2 4.1 1.34 0.14 8.27 0.32 0.38 0.03
ppo+sf               67.8 3.5 32.2 3.5 2.15 0.15 8.65 0.25 0.46 0.03
crowdnav_cv+sf       71.6 3.0 28.4 3.0 1.57 0.11 9.26 0.32 0.36 0.04
crowdnav_inferred+sf 65.6 3.1 34.2 3.3 1.41 0.11 8.84 0.38 0.39 0.03
barriernet           68.2 3.3 31.8 3.3 2.17 0.13 7.17 0.06 0.38 0.02
cvar_bf              72.4 3.1 27.6 3.1 2.38 0.13 7.85 0.17 0.40 0.03
"""),
    "unicycle": _rows("""
orca                 52.6 4.7 47.4 4.7 1.92 0.24 5.76 0.13 0.79 0.09
cbf_qp               61.4 3.4 38.6 3.4 2.25 0.18 6.60 0.13 0.75 0.09
cvar_bf_qp           58.6 3.9 41.4 3.9 2.11 0.21 6.63 0.14 0.80 0.10
adaptive_cvar_bf     56.2 4.4 43.8 4.4 2.01 0.22 6.52 0.15 0.82 0.10
ppo                  55.8 3.9 44.2 3.9 2.07 0.20 6.17 0.10 0.92 0.12
crowdnav_cv          46.6 2.4 53.4 2.4 0.59 0.10 7.84 0.23 0.42 0.05
crowdnav_inferred    47.4 3.4 52.6 3.4 0.73 0.12 7.70 0.24 0.52 0.06
ppo+sf               57.0 4.2 43.0 4.2 1.96 0.22 6.78 0.09 0.90 0.09
crowdnav_cv+sf       48.2 2.9 51.8 2.9 0.65 0.12 8.84 0.28 0.53 0.05
crowdnav_inferred+sf 46.8 3.6 53.2 3.6 0.70 0.14 8.16 0.29 0.60 0.06
barriernet           64.4 3.6 35.6 3.6 2.35 0.19 6.51 0.18 0.75 0.09
cvar_bf              66.2 3.9 33.8 3.9 2.38 0.21 6.86 0.12 0.70 0.08
"""),
}

# Table II, single integrator: case -> row -> metric. I: ORCA pedestrians, II: 30 pedestrians,
# III: pedestrian radius 0.5 m.
TABLE_II: dict[str, dict[str, dict[str, tuple[float, float]]]] = {
    "ood_orca": _rows("""
cvar_bf_qp 63.0 4.5 1.85 0.20 7.38 0.18 0.26 0.03
ppo        58.0 4.2 1.69 0.18 8.08 0.31 0.46 0.04
ppo+sf     63.2 3.7 1.90 0.16 8.58 0.38 0.46 0.03
cvar_bf    65.2 4.5 2.00 0.19 7.56 0.16 0.37 0.04
"""),
    "ood_dense": _rows("""
cvar_bf_qp 38.8 4.2 0.76 0.17 7.01 0.07 0.16 0.01
ppo        33.8 3.9 0.61 0.15 7.12 0.29 0.29 0.04
ppo+sf     39.8 3.9 0.86 0.16 7.60 0.22 0.27 0.04
cvar_bf    44.2 4.6 1.06 0.20 7.11 0.15 0.29 0.03
"""),
    "ood_large": _rows("""
cvar_bf_qp 57.4 6.7 1.59 0.29 7.42 0.17 0.24 0.03
ppo        51.4 5.8 1.40 0.25 7.88 0.34 0.43 0.04
ppo+sf     56.2 5.9 1.62 0.27 8.09 0.31 0.44 0.06
cvar_bf    61.6 4.4 1.88 0.19 7.55 0.16 0.36 0.04
"""),
}

#: What the paper says of its density figure (Fig. 4, unicycle; no values are published).
DENSITY_FIGURE_CLAIM = (
    "all methods decline as the crowd grows; the proposed method declines least "
    "(paper Fig. 4, unicycle, values not published)"
)
#: What the paper says of its runtime figure (Fig. 5; no values are published).
RUNTIME_FIGURE_CLAIM = (
    "closed-form CVaR per-step time stays nearly flat in the number of obstacles, "
    "sampling-based CVaR grows as O(N_obs N log N) (paper Fig. 5, Apple M4, one thread, "
    "values not published)"
)
