"""The simulator core: constants, rotations, parameters, state, dynamics, integrator, disturbances, `QuadSim`."""
