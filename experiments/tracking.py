"""Tracking at speed: the circle run in time on the pymunk rig, measured at the camera's frame rate.

    python -m experiments.tracking [--seeds 0 1 2] [--speeds 1 2 4] [--methods none geometric best]
                                   [--out tracking.json]

The paper's circle (Section 3.2.2: radius 200 mm, 0.8 pi rad/s, 51 targets 0.05 s apart, 2.5 s)
is commanded *in time* on the dynamic rig (:class:`cdpm_env.sim.rig.Rig`, ``fidelity="dynamic"``,
``dynamic_mode="run"``): the drive lengths move linearly from target to target, at the paper's
speed and at 2x and 4x it (targets 0.025 s and 0.0125 s apart). Inertia, cable elasticity and
damping then matter: the end-effector lags behind and leaves the path.

Protocol, per rig seed, speed and method:

1. The method's commands for the 51 circle targets. ``none``: the nominal command (Eq. 1 and the
   pretension rule). The compensators (``geometric``, ``best``) calibrate as in the benchmark, on
   a dynamic rig of the same truth seed in ``"settle"`` mode (their static measurements), and
   give their feed-forward commands for the targets; they know nothing of time.
2. From the home pose the rig ramps to the first command in ``APPROACH_S``, holds it for
   ``HOLD_S``, then runs the command profile, piecewise linear in time through the targets' commands;
   the simulator's state is recorded every 1 ms control substep.
3. The camera (Section 4.1: 340 frames/s) samples the pose at its frame times along the run
   (linear interpolation of the 1 ms states) and adds its noise (the scenario's sigma per axis,
   from ``default_rng(seed)``). The error of a frame at time t is its distance to the circle at t.
4. Reported: AT_p along the run (the largest frame error, ISO 9283 path accuracy of one run on
   measured frames), the same after the start (``atp_steady_mm``, from 20 % of the run on), the
   mean frame error, the true (noise-free) largest error, and the **lag**:
   the time shift tau minimising the mean squared distance between the true frames at t and the
   circle at t - tau (grid search, 0.1 ms resolution, |tau| <= 100 ms).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from cdpm_env.sim.rig import Rig
from cdpm_env.task import targets

CAMERA_FPS = 340.0  # Section 4.1
DT_S = 1e-3  # the simulator's control substep
APPROACH_S = 1.0
HOLD_S = 0.5
SPEEDS = (1.0, 2.0, 4.0)
#: ``atp_steady_mm`` leaves out the frames of the first 20 % of the run (72 degrees of the circle),
#: where the start from rest to full speed excites the body (the largest errors sit there).
STEADY_FRACTION = 0.2
METHODS = ("none", "geometric", "best")


def circle_at(t_s: np.ndarray, speed: float) -> np.ndarray:
    """The reference: the circle of Section 3.2.2 run ``speed`` times faster, at times ``t_s``."""
    return targets.circle(np.asarray(t_s) * speed)


def method_commands(method: str, scenario: str, seed: int, points_mm: np.ndarray) -> np.ndarray:
    """Drive lengths ``(n, m)`` of ``method`` for ``points_mm``, calibrated on rig ``seed``."""
    from cdpm_env.compensation.elastostatic_layer import ElastostaticCompensation
    from cdpm_env.compensation.layers import GeometricCompensation
    from cdpm_env.envs.compensation import CompensationEnv

    env = CompensationEnv(scenario=scenario, trajectory=points_mm, rig_seed=seed,
                          fidelity="dynamic")
    if method == "none":
        return env.nominal_command(points_mm)
    layer = {"geometric": GeometricCompensation, "best": ElastostaticCompensation}[method](env)
    layer.reset(seed=seed)
    return layer.command_for(points_mm)


def command_profile(commands_mm: np.ndarray, period_s: float, home_mm: np.ndarray
                    ) -> tuple[np.ndarray, int]:
    """Commands every ``DT_S``: approach, hold, then linear between targets ``period_s`` apart.
    Returns the rows and the index of the row at which the circle's clock starts (t = 0)."""
    n_app, n_hold = round(APPROACH_S / DT_S), round(HOLD_S / DT_S)
    s = np.arange(1, n_app + 1)[:, None] / n_app
    approach = home_mm + s * (commands_mm[0] - home_mm)
    hold = np.repeat(commands_mm[:1], n_hold, axis=0)
    t_targets = np.arange(len(commands_mm)) * period_s
    t_run = np.arange(1, round(t_targets[-1] / DT_S) + 1) * DT_S
    run = np.stack([np.interp(t_run, t_targets, commands_mm[:, i])
                    for i in range(commands_mm.shape[1])], axis=1)
    return np.concatenate([approach, hold, run]), n_app + n_hold


def lag_s(t_s: np.ndarray, xy_mm: np.ndarray, speed: float, max_s: float = 0.1,
          step_s: float = 1e-4) -> float:
    """The delay tau minimising mean |xy(t) - circle(t - tau)|^2 over a grid of tau."""
    taus = np.arange(-max_s, max_s + step_s / 2, step_s)
    cost = [np.mean(np.sum((xy_mm - circle_at(t_s - tau, speed)) ** 2, axis=1)) for tau in taus]
    return float(taus[int(np.argmin(cost))])


def track(method: str, seed: int, speed: float, scenario: str = "li2023",
          commands_mm: np.ndarray | None = None) -> dict:
    """One run of the circle at ``speed``; returns its metrics (see the module docstring)."""
    period_s = targets.CIRCLE_STEP_S / speed
    points = targets.circle()
    if commands_mm is None:
        commands_mm = method_commands(method, scenario, seed, points)
    rig = Rig(scenario, truth_seed=seed, fidelity="dynamic", dynamic_mode="run",
              control_period_s=DT_S)
    rows, start = command_profile(commands_mm, period_s, rig.home_command_mm)
    res = rig.execute(rows, measure=False)
    t_state = (np.arange(len(rows)) + 1 - start) * DT_S  # the state at the end of each row
    duration = (len(points) - 1) * period_s
    t_frame = np.arange(0.0, duration + 1e-12, 1.0 / CAMERA_FPS)
    true = np.stack([np.interp(t_frame, t_state, res.position_mm[:, i]) for i in range(2)], axis=1)
    noise = np.random.default_rng(seed).standard_normal(true.shape) * rig.truth.noise_sigma_mm
    measured = true + noise
    ref = circle_at(t_frame, speed)
    err = np.hypot(*(measured - ref).T)
    true_err = np.hypot(*(true - ref).T)
    steady = t_frame >= STEADY_FRACTION * duration
    return {"method": method, "seed": seed, "speed": speed, "frames": len(t_frame),
            "atp_mm": float(err.max()), "atp_steady_mm": float(err[steady].max()),
            "mean_error_mm": float(err.mean()),
            "true_max_error_mm": float(true_err.max()),
            "lag_ms": 1e3 * lag_s(t_frame, true, speed), "ok": bool(np.all(res.ok))}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--speeds", type=float, nargs="+", default=list(SPEEDS))
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--scenario", default="li2023")
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    rows = []
    for seed in args.seeds:
        for method in args.methods:
            commands = method_commands(method, args.scenario, seed, targets.circle())
            for speed in args.speeds:
                rows.append(track(method, seed, speed, args.scenario, commands))
                r = rows[-1]
                print(f"seed {seed} {method:9s} x{speed:g}: AT_p {r['atp_mm']:.3f} mm, after the "
                      f"start {r['atp_steady_mm']:.3f} mm, mean "
                      f"{r['mean_error_mm']:.3f} mm, lag {r['lag_ms']:.1f} ms", flush=True)
    if args.out:
        from experiments.cache import atomic_write

        atomic_write(args.out, json.dumps(rows, indent=1))
    print("\n| method | speed | AT_p mm | AT_p after the start mm | mean error mm | lag ms |")
    print("|---|---|---|---|---|---|")
    for method in args.methods:
        for speed in args.speeds:
            sel = [r for r in rows if r["method"] == method and r["speed"] == speed]
            med = {k: float(np.median([r[k] for r in sel]))
                   for k in ("atp_mm", "atp_steady_mm", "mean_error_mm", "lag_ms")}
            print(f"| {method} | {speed:g}x | {med['atp_mm']:.3f} | {med['atp_steady_mm']:.3f} | "
                  f"{med['mean_error_mm']:.3f} | {med['lag_ms']:.1f} |")


if __name__ == "__main__":
    main()
