"""A small example of a policy of your own trained on `diffquad.envs.QuadTask`: an MLP from the tracking error,
the attitude and the body rates straight to rotor speeds (no outer loop). See docs/extending.md, "Train your
own policy".

Modules: `policy` (its observation and `task_spec`), `train` (rsl-rl PPO; `python -m policies.example.train`),
`controller` (`ExampleMLPController`, the trained file in the evaluation).
"""
