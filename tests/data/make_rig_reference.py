"""Writes tests/data/rig_reference.npz: outputs of the rig as of commit 7d3654c (before the
unmodelled effects of issue #12), which tests/test_effects.py holds every effect-off scenario to,
bit for bit. Run from the repository root: ``python tests/data/make_rig_reference.py``."""

import numpy as np

from cdpm_env.sim.rig import Rig


def commands(rig, n=40, seed=7):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-300.0, 300.0, size=(n, 2))
    return rig.mechanism.nominal_command(pts) + rng.normal(0.0, 1.0, size=(n, rig.m))


def main():
    out = {}
    for name in ("li2023", "ideal", "geometric_only"):
        for fid in ("quasi_static", "kinematic", "dynamic"):
            n = 6 if fid == "dynamic" else 40
            rig = Rig(name, truth_seed=3, fidelity=fid)
            c = commands(rig, n)
            for rep in range(2):
                res = rig.execute(c)
                key = f"{name}/{fid}/{rep}"
                out[key + "/position"] = res.position_mm
                out[key + "/measured"] = res.measured_mm
                out[key + "/tensions"] = res.tensions_N
                out[key + "/free_length"] = res.free_length_mm
    np.savez_compressed("tests/data/rig_reference.npz", **out)


if __name__ == "__main__":
    main()
