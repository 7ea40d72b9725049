"""Teacher rollouts: one episode per MJX env, every env in one jitted ``lax.scan``."""

from mjx_octo.rollout.collect import (DEMO_RESET_STREAM, Rollouts, check_action_noise,
                                     collect_rollouts, joint_limits, make_chunk_fn)

__all__ = ["DEMO_RESET_STREAM", "Rollouts", "check_action_noise", "collect_rollouts",
           "joint_limits", "make_chunk_fn"]
