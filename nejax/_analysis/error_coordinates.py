"""The closed loop's error coordinates $(x, v, \\boldsymbol{x}_{-i}, \\rho \\mid w)$.

The raw `LoopState` holds zero padding, unused own-estimate blocks and the observer
states $\\xi_i$. The *live* coordinates keep the actions $x$, the derivatives $v$, the
others' estimates $\\boldsymbol{x}^i_{-i}$ (partial information) and, in place of
$\\xi_i$, the disturbance-estimate error $\\rho_i = w_i - (K_i v_i^{r-1} + \\xi_i)$
(with an internal model), followed by the exosystem states $w$. In them
$u_i + d_i = -(\\text{feedback}) + D_i \\rho_i$ and $\\dot\\rho_i = (S_i - K_i D_i)\\rho_i$,
so with an internal model the block before $w$ is autonomous: `nejax.certify` reads
its spectrum, and `nejax.exact_loss` integrates its quadratic costs.

The change of coordinates is linear, $z = P y$ and $y = T z$ (on states whose other
entries are zero), and only its $K$ entries depend on the agents' values:
`change_of_coordinates` builds numpy matrices from concrete gains, and
`traced_change_of_coordinates` builds the same matrices as JAX arrays that are
differentiable in $K$ (and work when $K$ is traced).
"""

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .._core.custom_types import Array
from .._games.sets import live_entries
from .._laws.agent import structural_internal_model
from .._loop.closed_loop import ClosedLoop, LoopState


class Coordinates(NamedTuple):
    """Index sets (`np.nonzero` tuples) of the live coordinates of a `LoopState`."""

    actions: tuple[np.ndarray, ...]
    derivatives: tuple[np.ndarray, ...]
    estimates: Optional[tuple[np.ndarray, ...]]
    observer: Optional[tuple[np.ndarray, ...]]
    exosystem: tuple[np.ndarray, ...]

    def sizes(self) -> dict:
        def n(idx):
            return 0 if idx is None else len(idx[0])

        return dict(
            actions=n(self.actions),
            derivatives=n(self.derivatives),
            estimates=n(self.estimates),
            observer=n(self.observer),
            exosystem=n(self.exosystem),
        )


def coordinates(loop: ClosedLoop) -> Coordinates:
    """The live entries of `loop`'s `LoopState`, from its static structure only."""
    game, agents = loop.game, loop.agents
    m = game.max_action_size
    r, q = agents.max_order, agents.exosystem_size
    sizes = np.asarray(game.action_sizes)
    orders = np.asarray(agents.orders)
    act = np.arange(m)[None, :] < sizes[:, None]
    der = (np.arange(r - 1)[None, :, None] < (orders[:, None, None] - 1)) & act[
        :, None, :
    ]
    exo = live_entries(agents.exosystem_sizes, q)
    est = None
    if loop.partial_information:
        est = np.nonzero(~loop.own_block_mask())
    obs = np.nonzero(exo) if structural_internal_model(agents).internal_model else None
    return Coordinates(np.nonzero(act), np.nonzero(der), est, obs, np.nonzero(exo))


class _Structure(NamedTuple):
    """`P`, `T` without their gain entries, and where each gain entry goes:
    `P[p_rows, p_cols] -= K[k_index]`, `T[t_rows, t_cols] -= K[k_index]`."""

    P: np.ndarray
    T: np.ndarray
    p_rows: np.ndarray
    p_cols: np.ndarray
    t_rows: np.ndarray
    t_cols: np.ndarray
    k_index: tuple[np.ndarray, np.ndarray, np.ndarray]
    raw_exosystem: np.ndarray


def raw_index(template: LoopState) -> tuple[LoopState, int]:
    """Each entry's position in `ravel_pytree(template)` (leaves in order, each
    flattened row-major), from the shapes only: works on traced templates."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    out, offset = [], 0
    for leaf in leaves:
        size = int(np.prod(np.shape(leaf)))
        out.append(np.arange(offset, offset + size).reshape(np.shape(leaf)))
        offset += size
    return jax.tree_util.tree_unflatten(treedef, out), offset


def _structure(loop: ClosedLoop, template: LoopState) -> _Structure:
    co = coordinates(loop)
    index, size = raw_index(template)
    sizes = co.sizes()
    rows = [index.actions[co.actions], index.derivatives[co.derivatives]]
    if co.estimates is not None:
        rows.append(index.estimates[co.estimates])
    num_plain = sum(len(r) for r in rows)
    live_w = index.exosystem[co.exosystem]
    num_z = num_plain + sizes["observer"] + len(live_w)
    P = np.zeros((num_z, size))
    T = np.zeros((size, num_z))
    plain = np.concatenate(rows) if rows else np.zeros(0, int)
    P[np.arange(num_plain), plain] = 1.0
    T[plain, np.arange(num_plain)] = 1.0
    w_cols = num_plain + sizes["observer"] + np.arange(len(live_w))
    P[w_cols, live_w] = 1.0
    T[live_w, w_cols] = 1.0
    p_rows, p_cols, t_rows, t_cols, ki, ka, kb = ([] for _ in range(7))
    if co.observer is not None:
        column = {int(j): c for c, j in enumerate(plain)}
        w_col = {int(j): c for c, j in zip(w_cols, live_w)}
        n_sizes = loop.game.action_sizes
        for k, (i, a) in enumerate(zip(*co.observer)):
            row = num_plain + k
            xi, w = index.observer[i, a], index.exosystem[i, a]
            r = loop.agents.orders[i]
            top = index.actions[i] if r == 1 else index.derivatives[i, r - 2]
            P[row, w] += 1.0
            P[row, xi] -= 1.0
            T[xi, row] = -1.0
            T[xi, w_col[int(w)]] += 1.0
            # rho = w - K v^{r-1} - xi and xi = w - K v^{r-1} - rho, over the live
            # entries of the top state (K is zero on the padded ones).
            for b in range(n_sizes[i]):
                j = int(top[b])
                p_rows.append(row)
                p_cols.append(j)
                t_rows.append(xi)
                t_cols.append(column[j])
                ki.append(i)
                ka.append(a)
                kb.append(b)
    as_int = lambda v: np.asarray(v, dtype=int)  # noqa: E731
    return _Structure(
        P,
        T,
        as_int(p_rows),
        as_int(p_cols),
        as_int(t_rows),
        as_int(t_cols),
        (as_int(ki), as_int(ka), as_int(kb)),
        np.asarray(index.exosystem).reshape(-1),
    )


def change_of_coordinates(loop: ClosedLoop, template: LoopState):
    """`(P, T)` as numpy arrays: the linear maps between the raw flattened `LoopState`
    $y$ and the live coordinates $z = (x, v, \\boldsymbol{x}_{-i}, \\rho, w)$: $z = P y$
    and, on states whose other entries are zero, $y = T z$ ($P T = I$). With
    $\\rho = w - K v^{r-1} - \\xi$, $T$ sets $\\xi = w - K v^{r-1} - \\rho$. The Jacobian
    in $z$ is $P A_{\\mathrm{raw}} T$. Needs concrete gains $K$."""
    st = _structure(loop, template)
    P, T = st.P.copy(), st.T.copy()
    if len(st.p_rows):
        k = np.asarray(loop.agents.K)[st.k_index]
        np.subtract.at(P, (st.p_rows, st.p_cols), k)
        np.subtract.at(T, (st.t_rows, st.t_cols), k)
    return P, T


def traced_change_of_coordinates(
    loop: ClosedLoop, template: LoopState
) -> tuple[Array, Array, np.ndarray]:
    """`(P, T, raw_w)`: the matrices of `change_of_coordinates` as JAX arrays,
    differentiable in (and valid for traced) gains $K$; `raw_w` are the positions of
    the exosystem states $w$ (all `N q` entries, padding included, in `(N, q)`
    row-major order) in the raw flattened state."""
    st = _structure(loop, template)
    dtype = loop.agents.K.dtype
    P, T = jnp.asarray(st.P, dtype), jnp.asarray(st.T, dtype)
    if len(st.p_rows):
        k = loop.agents.K[st.k_index]
        P = P.at[st.p_rows, st.p_cols].add(-k)
        T = T.at[st.t_rows, st.t_cols].add(-k)
    return P, T, st.raw_exosystem
