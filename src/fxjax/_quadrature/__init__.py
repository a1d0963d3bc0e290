"""The quadrature engine: `Σ` at the nodes of Gauss-Kronrod panels (closed form or one ODE
solve), the hazard at every node, `Λ` by the rule's weights, and an embedded error estimate
that decides the grid (`_engine`). `first_excursion(engine="quadrature")` and
`first_excursion_batch` are its two front ends.

- `_rule`: the Gauss-Kronrod rule and the Lagrange basis on its nodes;
- `_covariance`: `Σ` (and a shared mean) at the nodes;
- `_grid`: the shared grid, jump times as panel ends, report weights;
- `_candidate`: one corridor on the grid, with its error estimate;
- `_engine`: error control (refinement on concrete inputs, the contract under `jit`) and the
  single-corridor solve.
"""
