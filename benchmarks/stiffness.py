"""Does the stiffness factor X^sf (from EMG, or the skill's profile) change
what the TDE impedance law does? The paper's generalised reference on the
simulated Touch, the stiffness held at X = 1 (relaxed) and X = 3 (the top
of the learned range), with the default gains and with a smaller Gamma*eps
floor, on the nominal plant and under a 1 N push across the path.

Run::

    OPENBLAS_NUM_THREADS=1 python benchmarks/stiffness.py

Prints a Markdown table ``eps_nm | X | plant | rmse_mm | max_err_mm | tau_rms_nm``.
K_imp r = sat(r/phi) max(k_s X |r|, Gamma eps): X acts where k_s X |r| is
above the Gamma eps floor, i.e. when a disturbance opens the error, not in
fine tracking; the table shows how much.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
import control  # noqa: E402

from reflexd.skills.impedance import ImpedanceGains  # noqa: E402


class ConstantStiffness:
    """A stiffness stepper that holds X^sf (the (3, 1) row layout of the skill's)."""

    def __init__(self, x: float) -> None:
        self._row = np.array([[x], [0.0], [0.0]])

    def step(self) -> np.ndarray:
        return self._row


def main() -> None:
    skill, g = control.paper_reference()
    plants = control.plants(g)
    steppers = control.reference_steppers
    rows = []
    try:
        for eps in (ImpedanceGains().eps_nm, 0.001):
            for x in (1.0, 3.0):
                control.reference_steppers = lambda s, gg, x=x: (steppers(s, gg)[0], ConstantStiffness(x))
                for plant in ("nominal", "push 1N"):
                    r = control.run(skill, g, plants[plant], "tde", ImpedanceGains(eps_nm=eps))
                    rows.append((eps, x, plant, r["rmse_mm"], r["max_err_mm"], r["tau_rms_nm"]))
    finally:
        control.reference_steppers = steppers
    print("| eps_nm | X | plant | rmse_mm | max_err_mm | tau_rms_nm |")
    print("|---:|---:|---|---:|---:|---:|")
    for eps, x, plant, rmse, mx, trms in rows:
        print(f"| {eps:g} | {x:g} | {plant} | {rmse:.3f} | {mx:.3f} | {trms:.4f} |")


if __name__ == "__main__":
    main()
