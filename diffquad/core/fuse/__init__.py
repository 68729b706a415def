"""Graphs rewritten on per-env components and compiled: the rewrite (`scalarize`, with the op rules of
`components` and `component_linalg`) and the simulator's substep compiled on it (`compiled`)."""
