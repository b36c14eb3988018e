"""README's quickstart runs and does what it says."""

import pathlib
import re

import jax
import numpy as np


README = pathlib.Path(__file__).parents[1] / "README.md"


def test_quickstart_block_runs_and_reaches_the_ne():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    namespace: dict = {}
    # README's cost broadcasts `x[i] - x`, as users write it; the suite forbids that.
    with jax.numpy_rank_promotion("allow"):
        exec(compile(blocks[0], "README quickstart", "exec"), namespace)
    sol, x_star = namespace["sol"], namespace["x_star"]
    assert sol.status == "successful"
    np.testing.assert_allclose(np.asarray(sol.actions[-1]), np.asarray(x_star), atol=0.05)
    assert float(sol.ne_error[-1]) < 0.05 * float(sol.ne_error[0])
