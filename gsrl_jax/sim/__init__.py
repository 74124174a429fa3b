"""MJX ports of robosuite's Lift, PickPlaceCan, NutAssemblySquare and TwoArmTransport.

`build` turns robosuite's own model into an MJX-ready MjModel (cached on disk), `osc` is
robosuite's OSC_POSE and gripper controllers in JAX, `tasks` holds each task's placement,
reward, success and observations, and `env.make_env(task)` is the batched environment.
"""
