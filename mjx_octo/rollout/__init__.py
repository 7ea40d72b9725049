"""Teacher rollouts: one episode per MJX env, every env in one jitted ``lax.scan``."""

from mjx_octo.rollout.collect import Rollouts, collect_rollouts, joint_limits, make_chunk_fn

__all__ = ["Rollouts", "collect_rollouts", "joint_limits", "make_chunk_fn"]
