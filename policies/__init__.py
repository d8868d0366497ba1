"""Policies: DDPG/TD3/SAC agents, gymnasium tasks on the twin, training, artifacts, deployment.

- :mod:`tether.policies.agents`: ``DDPG``, ``TD3``, ``SAC``, ``make_agent``
- :mod:`tether.policies.tasks`: ``TetherEnv`` (``ReachEnv``, ``TrackEnv``), ``TaskConfig``, ``RewardWeights``,
  ``DomainRandomization``, ``TaskModel`` (observation + action adapter shared with deployment)
- :mod:`tether.policies.trainer`: the off-policy loop with exact checkpoints; :mod:`tether.policies.training`:
  one ``tether train`` run (outputs, evaluation, stop criteria, resume); :mod:`tether.policies.evaluation`
- :mod:`tether.policies.artifact`: ``save_artifact`` / ``load_artifact`` / ``load_policy``;
  :mod:`tether.policies.deploy`: ``ArtifactPolicy``, the runtime policy of an artifact

Importing the package registers the tasks with gymnasium (``tether/Reach-v0``, ``tether/Track-v0``).
"""

from .tasks import register_envs

register_envs()
