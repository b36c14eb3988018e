"""Adjoint choice for `nejax.tune`: RecursiveCheckpointAdjoint against BacksolveAdjoint.

One value-and-gradient of the tuning loss on the order-2 sensor network in partial
information (the scenario's graph, 8 disturbances, horizon 20, 101 saves, Tsit5,
rtol = atol = 1e-8): compile time, run time (best of 5) and XLA's temporary memory.

    python benchmarks/tune_adjoint.py
"""

import time

import diffrax
import jax


jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import nejax as nx  # noqa: E402
import nejax._tuning.tune_compiled as _tune  # noqa: E402
from nejax._tuning.tune_data import _draw_graphs  # noqa: E402


def main() -> None:
    sc = nx.scenarios.sensor_network(2, "partial")
    agents = sc.agents["internal_model"].broadcast(5)
    params = nx.gain_parameters(agents)
    w0s = nx.Box(sc.w0 * 0.5, sc.w0 * 1.5).sample(jax.random.PRNGKey(0), 8, sc.w0.shape)
    graphs = _draw_graphs(sc.graph, None, 5)
    grads = {}
    for adjoint in (diffrax.RecursiveCheckpointAdjoint(), diffrax.BacksolveAdjoint()):
        options = _tune._options(
            20.0, sc.x0, None, "zero_estimate", sc.estimates0, 101, None, 1e-8, 1e-8,
            None, 20_000, adjoint, sc.x_star, None,
        )
        def value_and_grad(params, w0s, options=options):
            return _tune._loss_and_grad_traced(
                params, agents, sc.game, w0s, jnp.ones(8), graphs,
                nx.integral_squared_error, options,
            )

        fn = jax.jit(value_and_grad)
        start = time.perf_counter()
        compiled = fn.lower(params, w0s).compile()
        compile_s = time.perf_counter() - start
        memory = compiled.memory_analysis()
        args = (params, w0s)
        runs = []
        for _ in range(5):
            start = time.perf_counter()
            out = jax.block_until_ready(compiled(*args))
            runs.append(time.perf_counter() - start)
        (value, _), grad = out
        grads[type(adjoint).__name__] = grad
        temp = getattr(memory, "temp_size_in_bytes", float("nan")) / 1e6
        print(
            f"{type(adjoint).__name__:28s} compile {compile_s:6.1f} s  run "
            f"{min(runs):.3f} s  temp memory {temp:.1f} MB  loss {float(value):.6f}"
        )
    a, b = (jax.flatten_util.ravel_pytree(g)[0] for g in grads.values())
    print(f"relative gradient difference: {float(jnp.linalg.norm(a - b) / jnp.linalg.norm(a)):.2e}")


if __name__ == "__main__":
    import jax.flatten_util  # noqa: F401

    main()
