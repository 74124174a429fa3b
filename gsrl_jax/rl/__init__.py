"""Offline RL learners (BCQ, IQL, IRIS) as pure TrainState update steps.

Every learner module exposes the same surface (`registry.Learner`; reach one by name through
`registry.LEARNERS`), so the pipeline and the evaluators treat them alike:
  Config                                   frozen dataclass, robomimic defaults (source named)
  init(key, obs_spec, action_dim, config)  -> State (pytree: TrainStates, target params, RNG key)
  update_step(state, batch)                -> (state, metrics), un-jitted
  update(state, batch)                     -> update_step, jitted
  initial_policy_state(state)              -> per-environment policy carry (a pytree)
  policy_step(state, obs, carry, key)      -> (action, carry); jittable, vmappable over envs
  act(state, obs, key) -> action           (BCQ, IQL: the stateless policy; IRIS has none)
`obs` in `policy_step`/`act` is ONE observation (no batch dim); vmap them for batched rollouts.
"""
