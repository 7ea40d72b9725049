"""The Panda MuJoCo model: the packaged primitive-geometry MJCF, or a user's menagerie arm.

Everything downstream (env, renderer, evaluation) loads the robot through
``load_mj_model`` so that names, joint order and physics options are the same everywhere.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax.numpy as jnp
import mujoco
import numpy as np

PANDA_XML: Path = Path(__file__).resolve().parents[1] / "assets" / "panda.xml"
MENAGERIE_ENV_VAR = "MJX_OCTO_MENAGERIE"

JOINT_NAMES: tuple[str, ...] = tuple(f"joint{i}" for i in range(1, 8))
ACTUATOR_NAMES: tuple[str, ...] = tuple(f"actuator{i}" for i in range(1, 8))
FINGERTIP_SITE = "fingertip"
HAND_BODY = "hand"
TARGET_BODY = "target"
TARGET_GEOM = "target_geom"
CAMERAS: tuple[str, ...] = ("overhead", "wrist")

# Franka's published joint limits (rad) and menagerie's "home" (ready) pose.
JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
HOME_QPOS = np.array([0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853])

# Files looked for, in order, in a menagerie franka_emika_panda directory.
_MENAGERIE_FILES = ("panda.xml", "mjx_panda.xml")
_PREFIX = "menagerie_"


class PandaModelError(ValueError):
  """A model file or directory that cannot give the 7-joint Panda this project needs."""


def load_mj_model(menagerie_dir: str | os.PathLike | None = None) -> mujoco.MjModel:
  """Load the packaged Panda, or (argument or $MJX_OCTO_MENAGERIE) a menagerie arm in our scene.

  A menagerie ``franka_emika_panda`` directory contributes only the arm's bodies, meshes and
  inertias; its finger joints become fixed, and the scene, cameras, fingertip site, servos and
  physics options stay ours, so the env contract (nq = nv = nu = 7) holds either way.
  """
  if menagerie_dir is None:
    menagerie_dir = os.environ.get(MENAGERIE_ENV_VAR) or None
  if menagerie_dir is None:
    model = mujoco.MjModel.from_xml_path(str(PANDA_XML))
  else:
    model = _load_with_menagerie_arm(Path(menagerie_dir))
  check_model(model, where=str(menagerie_dir or PANDA_XML))
  return model


def check_model(model: mujoco.MjModel, where: str) -> None:
  """Fail loudly if ``model`` breaks the env contract (docs/CONTRACTS.md)."""
  if (model.nq, model.nv, model.nu, model.nmocap) != (7, 7, 7, 1):
    raise PandaModelError(
        f"{where}: need nq = nv = nu = 7 and nmocap = 1, got nq={model.nq} nv={model.nv} "
        f"nu={model.nu} nmocap={model.nmocap}")
  required = [(mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
  required += [(mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in ACTUATOR_NAMES]
  required += [(mujoco.mjtObj.mjOBJ_SITE, FINGERTIP_SITE), (mujoco.mjtObj.mjOBJ_BODY, TARGET_BODY),
               (mujoco.mjtObj.mjOBJ_GEOM, TARGET_GEOM)]
  required += [(mujoco.mjtObj.mjOBJ_CAMERA, n) for n in CAMERAS]
  missing = [name for kind, name in required if mujoco.mj_name2id(model, kind, name) < 0]
  if missing:
    raise PandaModelError(f"{where}: model lacks required element(s) {missing}")
  for i, name in enumerate(JOINT_NAMES):
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if model.jnt_qposadr[jid] != i:
      raise PandaModelError(
          f"{where}: joint {name} must be qpos[{i}], is qpos[{model.jnt_qposadr[jid]}]")


def pose_scene(model: mujoco.MjModel, data: mujoco.MjData, qpos: np.ndarray,
               target: np.ndarray) -> None:
  """Put a C-MuJoCo scene at an env state for rendering: ``(qpos, target)`` is all it takes."""
  data.qpos[:] = qpos
  data.qvel[:] = 0.0
  data.mocap_pos[0] = target
  mujoco.mj_kinematics(model, data)
  mujoco.mj_comPos(model, data)
  mujoco.mj_camlight(model, data)  # cameras and lights follow the bodies


def _find_menagerie_file(directory: Path) -> Path:
  if not directory.is_dir():
    raise PandaModelError(
        f"menagerie dir {str(directory)!r} (argument menagerie_dir or ${MENAGERIE_ENV_VAR}) "
        "does not exist or is not a directory; point it at mujoco_menagerie/franka_emika_panda")
  for name in _MENAGERIE_FILES:
    if (directory / name).is_file():
      return directory / name
  raise PandaModelError(
      f"menagerie dir {str(directory)!r} has none of {list(_MENAGERIE_FILES)}; point "
      f"menagerie_dir / ${MENAGERIE_ENV_VAR} at mujoco_menagerie/franka_emika_panda")


def _load_with_menagerie_arm(directory: Path) -> mujoco.MjModel:
  """Our scene with its arm subtree swapped for the menagerie arm (fingers welded)."""
  path = _find_menagerie_file(directory)
  try:
    arm = mujoco.MjSpec.from_file(str(path))
  except Exception as e:  # mujoco raises ValueError with the parser message
    raise PandaModelError(f"{path}: could not parse ({e})") from e
  if arm.body("link0") is None or arm.body(HAND_BODY) is None:
    raise PandaModelError(f"{path}: expected bodies 'link0' and '{HAND_BODY}' (menagerie Panda)")
  # Only the arm's bodies come over: its finger slides, the tendon/equality coupling them,
  # its servos (tuned for another timestep) and its 9-dof keyframes all go.
  for group in (arm.tendons, arm.equalities, arm.actuators, arm.keys, arm.sensors):
    for element in list(group):
      arm.delete(element)
  for joint in list(arm.joints):
    if joint.name not in JOINT_NAMES:
      arm.delete(joint)
  mesh_root = (path.parent / (arm.meshdir or "")).resolve()
  for mesh in arm.meshes:
    if mesh.file and not os.path.isabs(mesh.file):
      mesh.file = str(mesh_root / mesh.file)  # attach would resolve it against our asset dir

  ours_model = mujoco.MjModel.from_xml_path(str(PANDA_XML))
  hand_extras = _hand_extras(ours_model)
  scene = mujoco.MjSpec.from_file(str(PANDA_XML))
  arm.option.integrator = scene.option.integrator  # else attach warns about the mismatch
  scene.delete(scene.body("link0"))
  frame = scene.worldbody.add_frame()
  frame.attach_body(arm.body("link0"), _PREFIX, "")

  for group in (scene.bodies, scene.joints, scene.geoms, scene.sites, scene.cameras, scene.lights):
    for element in group:
      if element.name.startswith(_PREFIX):
        element.name = element.name[len(_PREFIX):]
  packaged = mujoco.MjSpec.from_file(str(PANDA_XML))
  for name in JOINT_NAMES:  # the servo gains are tuned for the packaged damping/armature
    joint, ref = scene.joint(name), packaged.joint(name)
    joint.damping, joint.armature = ref.damping, ref.armature
  for ref in packaged.actuators:  # deleting our arm deleted the servos that drove it
    scene.add_actuator(
        name=ref.name, target=ref.target, trntype=ref.trntype, dyntype=ref.dyntype,
        gaintype=ref.gaintype, biastype=ref.biastype, gainprm=ref.gainprm, biasprm=ref.biasprm,
        ctrlrange=ref.ctrlrange, ctrllimited=ref.ctrllimited, forcelimited=ref.forcelimited)
  for geom in scene.geoms:
    geom.contype, geom.conaffinity = 0, 0
  hand = scene.body(HAND_BODY)
  hand.add_site(name=FINGERTIP_SITE, **hand_extras["site"])
  hand.add_camera(name="wrist", **hand_extras["camera"])
  try:
    return scene.compile()
  except Exception as e:
    raise PandaModelError(f"{path}: menagerie arm did not compile inside our scene ({e})") from e


def _hand_extras(model: mujoco.MjModel) -> dict[str, dict]:
  """Fingertip site and wrist camera of the packaged hand, to re-mount on another hand."""
  site, cam = model.site(FINGERTIP_SITE), model.camera("wrist")
  return {
      "site": dict(pos=site.pos.copy(), size=site.size.copy(), rgba=site.rgba.copy(),
                   group=int(site.group[0])),
      "camera": dict(pos=cam.pos.copy(), quat=cam.quat.copy(), fovy=float(cam.fovy[0])),
  }


class SiteFK:
  """Forward kinematics of one site on a serial hinge chain, in jnp (works under jit/vmap).

  The env needs the fingertip at the NEW qpos after every step; ``mjx.kinematics`` would
  give it too, but costs a full tree pass and (on CPU) ~10 s of extra XLA compile per
  jitted function. This is a dozen 3x3 products, built from the model's own constants and
  tested against ``mj_kinematics`` (tests/test_kinematics.py).
  """

  def __init__(self, model: mujoco.MjModel, site: str = FINGERTIP_SITE):
    site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    if site_id < 0:
      raise PandaModelError(f"SiteFK: model has no site {site!r}")
    links = []
    body = int(model.site_bodyid[site_id])
    while body != 0:
      nj, adr = int(model.body_jntnum[body]), int(model.body_jntadr[body])
      if nj > 1 or (nj == 1 and model.jnt_type[adr] != mujoco.mjtJoint.mjJNT_HINGE):
        raise PandaModelError(f"SiteFK: body {model.body(body).name!r} needs at most one hinge")
      rot = np.zeros(9)
      mujoco.mju_quat2Mat(rot, model.body_quat[body])
      joint = (int(model.jnt_qposadr[adr]), model.jnt_axis[adr].copy(), model.jnt_pos[adr].copy()
               ) if nj else None
      links.append((model.body_pos[body].copy(), rot.reshape(3, 3), joint))
      body = int(model.body_parentid[body])
    self._links = links[::-1]
    self._site_pos = model.site_pos[site_id].copy()

  def __call__(self, qpos: jnp.ndarray) -> jnp.ndarray:
    pos, rot = jnp.zeros(3, qpos.dtype), jnp.eye(3, dtype=qpos.dtype)
    for body_pos, body_rot, joint in self._links:
      pos, rot = pos + rot @ body_pos.astype(qpos.dtype), rot @ body_rot.astype(qpos.dtype)
      if joint is not None:
        adr, axis, anchor = joint
        jrot = _axis_rotation(jnp.asarray(axis, qpos.dtype), qpos[adr])
        anchor = jnp.asarray(anchor, qpos.dtype)
        pos, rot = pos + rot @ (anchor - jrot @ anchor), rot @ jrot
    return pos + rot @ self._site_pos.astype(qpos.dtype)


def _axis_rotation(axis: jnp.ndarray, angle: jnp.ndarray) -> jnp.ndarray:
  """Rodrigues: rotation matrix of ``angle`` about unit ``axis``."""
  x, y, z = axis
  k = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=angle.dtype)
  return jnp.eye(3, dtype=angle.dtype) + jnp.sin(angle) * k + (1 - jnp.cos(angle)) * (k @ k)
