"""A small synthetic prepared trial (no OpenSim) for fast tests of the pipeline around the solver."""
import numpy as np

from mcmc_coord.trial import PreparedTrial


def synthetic_trial(frames=6, per_leg=5, seed=0, tendon="compliant") -> PreparedTrial:
    rng = np.random.default_rng(seed)
    legs = ("l", "r")
    muscles = tuple(f"m{i}_{s}" for s in legs for i in range(per_leg))
    coords = ("pelvis_tilt", "pelvis_ty") + tuple(f"{c}_{s}" for s in legs for c in ("hip_flexion", "knee_angle", "ankle_angle"))
    M, C = len(muscles), len(coords)
    ma = np.zeros((frames, M, C))
    for leg, side in enumerate(legs):
        for i in range(per_leg):
            m = leg * per_leg + i
            crossed = rng.choice(3, size=rng.integers(1, 3), replace=False)
            for c in crossed:
                ma[:, m, 2 + leg * 3 + c] = rng.normal(0, 0.04) + 0.005 * np.sin(np.arange(frames) + m)
    G = 8 if tendon == "compliant" else 2
    grid = 0.01 + 0.99 * np.linspace(0, 1, G) ** 1.6
    fmax = rng.uniform(500, 3000, M)
    base_cap = fmax * rng.uniform(0.6, 1.0, (frames, 1, M))
    slope = 1.0 - 0.15 * grid[None, :, None] if tendon == "compliant" else np.ones((1, G, 1))
    cap = base_cap * slope
    passive = np.abs(rng.normal(0, 20, (frames, 1, M))) * np.ones((1, G, 1))
    tendon_force = grid[None, :, None] * cap + passive
    ids = np.einsum("fmc,fm->fc", ma, base_cap[:, 0] * rng.uniform(0.05, 0.3, (frames, M))) + rng.normal(0, 2, (frames, C))
    J = 2
    return PreparedTrial(
        name="synthetic", muscles=muscles, coordinates=coords, all_coordinates=coords, joints=("knee_l", "knee_r"),
        leg="l", body_weight_n=700.0, tendon=tendon, initial_activation=0.125,
        time=np.linspace(0, 0.1 * (frames - 1), frames), q=np.zeros((frames, C)), qdot=np.zeros((frames, C)),
        id_moments=ids, moment_arms=ma, activation_grid=grid, active_capacity=cap, passive_force=passive,
        tendon_force=tendon_force, max_isometric_force=fmax, min_activation=np.full(M, 0.01),
        reserve_strength=np.array([100.0, 100.0] + [1.0] * 6), reaction_base=rng.normal(0, 50, (frames, J, 6)),
        reaction_map=rng.normal(0, 0.5, (frames, J, 6, M + C)), grf_vertical=np.abs(rng.normal(600, 50, (frames, 2))),
        meta={"cache_key": f"synthetic-{seed}"},
    )
