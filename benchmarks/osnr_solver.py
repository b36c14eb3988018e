"""Tsit5 vs Kvaerno5 on the OSNR loops: steps, run time (compiled) and accuracy.

Run: `/work/venv/bin/python benchmarks/osnr_solver.py`. The reference is Tsit5 at
rtol = atol = 1e-10; each solver runs at the scenario's tolerance (1e-6) and at 1e-8.
"""

import time

import diffrax
import jax


jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from nejax import scenarios  # noqa: E402


def run(sc, scheme, solver, tol):
    sol = sc.simulate(scheme, solver=solver, rtol=tol, atol=tol, max_steps=1_000_000)
    jax.block_until_ready(sol.actions)  # compile
    t = time.perf_counter()
    sol = sc.simulate(scheme, solver=solver, rtol=tol, atol=tol, max_steps=1_000_000)
    jax.block_until_ready(sol.actions)
    return sol, time.perf_counter() - t


def main():
    sc = scenarios.osnr("full")
    for scheme in sc.schemes:
        ref, _ = run(sc, scheme, diffrax.Tsit5(), 1e-10)
        for solver in (diffrax.Tsit5(), diffrax.Kvaerno5()):
            for tol in (1e-6, 1e-8):
                sol, dt = run(sc, scheme, solver, tol)
                err = float(np.max(np.abs(np.asarray(sol.actions - ref.actions))))
                print(
                    f"{scheme:<15} {type(solver).__name__:<9} tol {tol:.0e}: "
                    f"{int(sol.stats['num_steps']):>6} steps, {dt:6.2f} s, "
                    f"max |x - x_ref| = {err:.1e}, {sol.status}"
                )


if __name__ == "__main__":
    main()
