"""xadap: a learned adaptive low-level controller (PPO with a privileged latent, then an RMA adaptation
module from a 0.5-s history: 50 periods), after Zhang, Loquercio, Tang, Wang, Malik, Mueller, "A
learning-based quadcopter controller with extreme adaptation" (IEEE T-RO 2025). See docs/xadap.md.

Modules: `interface` (observation layout, action mix, privileged vector, sizes), `step` (the one control
step: observation, history, latent, action; the task spec), `outer_loop` (tilt-prioritised position
controller), `network` (the torch networks), `controller`
(`XAdapController`, registered as "xadap"), `checkpoint` (file format), `training` (phases 1 and 2; needs
rsl-rl), `actor` (the rsl-rl model of phase 1).
"""

from policies.xadap.controller import XAdapController, export_torchscript

__all__ = ["XAdapController", "export_torchscript"]
