"""Batch rendering of sim states with a spawn pool of ``mujoco.Renderer`` workers."""

from render.batch_renderer import BatchRenderer, default_num_workers

__all__ = ["BatchRenderer", "default_num_workers"]
