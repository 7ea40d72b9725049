"""One render worker process: its own GL context, writing frames into shared memory.

Runs in a ``spawn``-ed child. ``MUJOCO_GL`` must be set before mujoco is first
imported (mujoco picks the GL platform at import time). Unpickling the spec's
``MjModel`` imports mujoco before :func:`main` runs, so the parent puts the
backend into the child's environment, and :func:`main` checks what mujoco chose.
"""

from __future__ import annotations

import ctypes
import os
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np

# Backends mujoco's Python bindings can use headless on Linux.
BACKENDS = ("osmesa", "egl")
# How frames leave the GL buffer: "sync" (mjr_readPixels: each image waits for the GPU) or
# "pbo" (each image is queued into a pixel buffer object and the batch is mapped at its end,
# so a GPU driver need not stall per image). The pixels are the same (tests/test_renderer.py).
READBACKS = ("sync", "pbo")


@dataclass(frozen=True)
class WorkerSpec:
  """Everything a worker needs to build identical renderers (picklable)."""
  model: Any  # mujoco.MjModel, XML text, or a path to an XML file
  cameras: tuple[tuple[str, int], ...]  # (camera name, square size) per output
  shm_name: str
  capacity: int  # frames per camera the shared block holds
  backend: str = "osmesa"
  shadows: bool = False
  offsamples: int | None = None  # MSAA samples of the offscreen buffer; None = the model's
  target_body: str = "target"
  readback: str = "sync"  # one of READBACKS


def frame_bytes(cameras: tuple[tuple[str, int], ...]) -> int:
  """Bytes of one frame of every camera (uint8 RGB)."""
  return sum(size * size * 3 for _, size in cameras)


def shm_views(buf, cameras: tuple[tuple[str, int], ...], capacity: int) -> list:
  """Per-camera ``(capacity, S, S, 3)`` uint8 views into one shared block, in order."""
  views, offset = [], 0
  for _, size in cameras:
    n = capacity * size * size * 3
    views.append(np.ndarray((capacity, size, size, 3), np.uint8, buffer=buf, offset=offset))
    offset += n
  return views


def _load_model(model: Any):
  import mujoco

  if isinstance(model, mujoco.MjModel):
    return model
  text = str(model)
  if text.lstrip().startswith("<"):
    return mujoco.MjModel.from_xml_string(text)
  return mujoco.MjModel.from_xml_path(text)


class FrameRenderer:
  """Renders (qpos, target) states from each camera; pixels depend only on the state.

  One GL context and one ``MjrContext`` sized for the largest camera; smaller
  cameras draw into a corner viewport of the same offscreen buffer. (One
  ``mujoco.Renderer`` per camera would mean a context switch per image.)
  """

  def __init__(self, spec: WorkerSpec):
    import mujoco

    self._mj = mujoco
    model = _load_model(spec.model)
    biggest = max(size for _, size in spec.cameras)
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, biggest)
    model.vis.global_.offheight = max(model.vis.global_.offheight, biggest)
    if spec.offsamples is not None:
      model.vis.quality.offsamples = int(spec.offsamples)
    if spec.shadows:  # the Panda MJCF ships with shadows off; this turns them on for real
      model.light_castshadow[:] = 1
      model.vis.quality.shadowsize = model.vis.quality.shadowsize or 4096
    self.model = model
    self.data = mujoco.MjData(model)
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, spec.target_body)
    if body < 0 or model.body_mocapid[body] < 0:
      raise ValueError(f"render model: no mocap body named {spec.target_body!r}")
    self.mocap_id = int(model.body_mocapid[body])
    self.views = []  # (camera, viewport, scratch buffer) per output
    for name, size in spec.cameras:
      cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
      if cam_id < 0:
        raise ValueError(f"render model: no camera named {name!r}")
      cam = mujoco.MjvCamera()
      cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
      cam.fixedcamid = cam_id
      self.views.append((cam, mujoco.MjrRect(0, 0, size, size), np.empty((size, size, 3), np.uint8)))
    self.gl = mujoco.GLContext(biggest, biggest)
    self.gl.make_current()
    self.ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
    mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.ctx)
    self.scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
    self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = spec.shadows
    self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = spec.shadows
    self.option = mujoco.MjvOption()
    self.perturb = mujoco.MjvPerturb()
    if spec.readback not in READBACKS:
      raise ValueError(f"render worker: readback {spec.readback!r} is not one of {READBACKS}")
    sizes = [size for _, size in spec.cameras]
    self.pbo = _PixelBuffers(mujoco, self.ctx, sizes, spec.capacity) \
        if spec.readback == "pbo" else None

  def render_into(self, qpos, target, outs: list, start: int = 0) -> None:
    """Render ``len(qpos)`` frames into ``outs[c][start + i]`` for each camera ``c``."""
    mj, m, d = self._mj, self.model, self.data
    self.gl.make_current()
    k = qpos.shape[1]
    for i in range(qpos.shape[0]):
      d.qpos[:] = m.qpos0
      d.qpos[:k] = qpos[i]
      d.qvel[:] = 0
      d.mocap_pos[self.mocap_id] = target[i]
      mj.mj_forward(m, d)
      for c, ((cam, rect, buf), out) in enumerate(zip(self.views, outs)):
        mj.mjv_updateScene(m, d, self.option, self.perturb, cam, mj.mjtCatBit.mjCAT_ALL, self.scene)
        mj.mjr_render(rect, self.scene, self.ctx)
        if self.pbo is not None:
          self.pbo.queue(c, i, rect.width)
        else:
          mj.mjr_readPixels(buf, None, rect, self.ctx)
          out[start + i] = buf[::-1]  # GL rows run bottom-up
    if self.pbo is not None:
      self.pbo.collect(qpos.shape[0], outs, start)

  def close(self) -> None:
    if self.pbo is not None:
      self.pbo.free()
    self.ctx.free()
    self.gl.free()


class _PixelBuffers:
  """One pixel buffer object per (camera, batch slot): ``queue`` resolves the offscreen
  buffer as ``mjr_readPixels`` does (multisample blit, then RGB bytes at alignment 1) but
  into a PBO, without waiting; ``collect`` maps them once the batch is drawn."""

  def __init__(self, mj: Any, ctx: Any, sizes: list[int], capacity: int):
    from OpenGL import GL  # like mujoco, only once the worker has chosen its GL backend

    self.GL, self.mj, self.ctx, self.sizes = GL, mj, ctx, sizes
    self.ids = [[int(b) for b in np.atleast_1d(GL.glGenBuffers(capacity))] for _ in sizes]
    for c, size in enumerate(sizes):
      for b in self.ids[c]:
        GL.glBindBuffer(GL.GL_PIXEL_PACK_BUFFER, b)
        GL.glBufferData(GL.GL_PIXEL_PACK_BUFFER, size * size * 3, None, GL.GL_STREAM_READ)
    GL.glBindBuffer(GL.GL_PIXEL_PACK_BUFFER, 0)

  def queue(self, camera: int, slot: int, size: int) -> None:
    GL, mj, ctx = self.GL, self.mj, self.ctx
    if ctx.offSamples:
      GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, ctx.offFBO)
      GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, ctx.offFBO_r)
      GL.glBlitFramebuffer(0, 0, size, size, 0, 0, size, size, GL.GL_COLOR_BUFFER_BIT,
                           GL.GL_NEAREST)
      GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, ctx.offFBO_r)
    else:
      GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, ctx.offFBO)
    GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)
    GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
    GL.glBindBuffer(GL.GL_PIXEL_PACK_BUFFER, self.ids[camera][slot])
    GL.glReadPixels(0, 0, size, size, GL.GL_RGB, GL.GL_UNSIGNED_BYTE, ctypes.c_void_p(0))
    GL.glBindBuffer(GL.GL_PIXEL_PACK_BUFFER, 0)
    mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN, ctx)  # mjr_render's own binding

  def collect(self, n: int, outs: list, start: int) -> None:
    GL = self.GL
    for c, (size, out) in enumerate(zip(self.sizes, outs)):
      nbytes = size * size * 3
      for i in range(n):
        GL.glBindBuffer(GL.GL_PIXEL_PACK_BUFFER, self.ids[c][i])
        ptr = GL.glMapBufferRange(GL.GL_PIXEL_PACK_BUFFER, 0, nbytes, GL.GL_MAP_READ_BIT)
        if not ptr:
          raise RuntimeError(f"render worker: glMapBufferRange failed (GL error {GL.glGetError()})")
        frame = np.ctypeslib.as_array(ctypes.cast(ptr, ctypes.POINTER(ctypes.c_uint8)),
                                      (size, size, 3))
        out[start + i] = frame[::-1]  # GL rows run bottom-up
        GL.glUnmapBuffer(GL.GL_PIXEL_PACK_BUFFER)
    GL.glBindBuffer(GL.GL_PIXEL_PACK_BUFFER, 0)

  def free(self) -> None:
    for ids in self.ids:
      self.GL.glDeleteBuffers(len(ids), ids)


def write_rows(files: list[tuple[str, int]], views: list, start: int, n: int) -> None:
  """Write slots ``[0, n)`` of each camera to rows ``[start, start + n)`` of its ``.npy`` file.

  ``pwrite`` from the shared block: no copy through the parent, and no page faults
  on a fresh file mapping (which run ~5x slower than ``write`` on Linux).
  """
  for (path, header), view in zip(files, views):
    buf = memoryview(view[:n]).cast("B")
    offset = header + start * view[0].nbytes
    fd = os.open(path, os.O_WRONLY)
    try:
      done = 0
      while done < len(buf):
        done += os.pwrite(fd, buf[done:], offset + done)
    finally:
      os.close(fd)
      buf.release()


def main(spec: WorkerSpec, conn) -> None:
  """Worker loop: ``("render", qpos, target, files, start)`` -> frames in slots ``[0, n)``
  (and, with ``files``, in rows ``start..`` of those ``.npy`` files); ``("stop",)`` ends."""
  renderer, shm = None, None
  try:
    os.environ["MUJOCO_GL"] = spec.backend
    os.environ["PYOPENGL_PLATFORM"] = spec.backend
    import mujoco
    from mujoco.rendering.classic import gl_context

    chosen = getattr(gl_context, "_MUJOCO_GL", spec.backend)
    if chosen != spec.backend:
      raise RuntimeError(f"render worker: mujoco was imported with MUJOCO_GL={chosen!r} before the "
                         f"worker could select {spec.backend!r}")
    from multiprocessing import shared_memory

    # spawn children share the parent's resource tracker, which keeps names in a set:
    # attaching re-registers the same name, and the parent's unlink clears it.
    shm = shared_memory.SharedMemory(name=spec.shm_name)
    outs = shm_views(shm.buf, spec.cameras, spec.capacity)
    renderer = FrameRenderer(spec)
    conn.send(("ready", {"pid": os.getpid(), "mujoco": mujoco.__version__,
                         "readback": "sync" if renderer.pbo is None else "pbo"}))
  except BaseException:  # noqa: BLE001 -- report every start failure to the parent
    conn.send(("error", traceback.format_exc()))
    return
  try:
    while True:
      msg = conn.recv()
      if msg[0] == "stop":
        break
      try:
        _, qpos, target, files, start = msg
        renderer.render_into(qpos, target, outs)
        if files:
          write_rows(files, outs, start, qpos.shape[0])
        conn.send(("done", int(qpos.shape[0])))
      except Exception:  # noqa: BLE001
        conn.send(("error", traceback.format_exc()))
  except (EOFError, KeyboardInterrupt):
    pass
  finally:
    del outs
    if renderer is not None:
      renderer.close()
    shm.close()
