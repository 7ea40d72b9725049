"""The Panda model against an independent oracle: Franka's published modified-DH parameters.

The oracle is plain numpy and shares nothing with the MJCF: if a link offset, joint axis or
the hand/fingertip offset drifted, the fingertip would move by centimetres.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_octo.envs import panda_model
from mjx_octo.envs.panda_model import (HOME_QPOS, JOINT_LOWER, JOINT_UPPER, PandaModelError,
                                       SiteFK, load_mj_model)

# Franka Emika's published kinematics (Craig convention), joints 1..7, then the flange.
DH_A = [0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088, 0.0]
DH_D = [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0, 0.107]
DH_ALPHA = [0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2, 0.0]
HAND_ROT_Z = -np.pi / 4  # the hand is mounted at -45 degrees about the flange z
FLANGE_TO_FINGERTIP = 0.1034  # Franka's flange-to-TCP distance for the hand

NUM_RANDOM = 20
TOL = 0.01  # m, what the brief asks; the model in fact matches to ~1e-6


def _rot_x(a: float) -> np.ndarray:
  c, s = np.cos(a), np.sin(a)
  return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rot_z(a: float) -> np.ndarray:
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x: float, y: float, z: float) -> np.ndarray:
  t = np.eye(4)
  t[:3, 3] = x, y, z
  return t


def dh_hand_and_fingertip(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """World pose of the hand frame (4x4) and the fingertip position, from DH alone."""
  t = np.eye(4)
  for i, theta in enumerate(list(q) + [0.0]):  # the flange is a fixed 8th frame
    t = t @ _rot_x(DH_ALPHA[i]) @ _trans(DH_A[i], 0, 0) @ _rot_z(theta) @ _trans(0, 0, DH_D[i])
  hand = t @ _rot_z(HAND_ROT_Z)
  return hand, (hand @ _trans(0, 0, FLANGE_TO_FINGERTIP))[:3, 3]


def _configs() -> np.ndarray:
  rng = np.random.default_rng(0)
  return np.concatenate([HOME_QPOS[None], rng.uniform(JOINT_LOWER, JOINT_UPPER, (NUM_RANDOM, 7))])


def _c_poses(model: mujoco.MjModel, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  data = mujoco.MjData(model)
  tips, hands = [], []
  for q in qs:
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    tips.append(data.site("fingertip").xpos.copy())
    hands.append(data.body("hand").xmat.reshape(3, 3).copy())
  return np.array(tips), np.array(hands)


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
  return load_mj_model()


def test_home_fingertip_matches_dh(model):
  tips, _ = _c_poses(model, HOME_QPOS[None])
  _, expected = dh_hand_and_fingertip(HOME_QPOS)
  np.testing.assert_allclose(tips[0], expected, atol=1e-4)
  assert 0.5 < expected[0] < 0.6 and abs(expected[1]) < 1e-6  # arm out in front, z ~ 0.52


def test_mujoco_c_fingertip_and_hand_match_dh(model):
  qs = _configs()
  tips, hands = _c_poses(model, qs)
  for q, tip, hand in zip(qs, tips, hands):
    dh_hand, dh_tip = dh_hand_and_fingertip(q)
    assert np.linalg.norm(tip - dh_tip) < TOL, (q, tip, dh_tip)
    np.testing.assert_allclose(hand, dh_hand[:3, :3], atol=1e-4)


def test_env_fk_and_mjx_match_dh(model):
  qs = _configs()
  expected = np.array([dh_hand_and_fingertip(q)[1] for q in qs])
  fk = np.asarray(jax.jit(jax.vmap(SiteFK(model)))(jnp.asarray(qs, jnp.float32)))
  np.testing.assert_allclose(fk, expected, atol=1e-4)  # the env's own fingertip FK
  mx = mjx.put_model(model)
  site = model.site("fingertip").id

  def mjx_tip(q):
    return mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=q)).site_xpos[site]

  tips = np.asarray(jax.jit(jax.vmap(mjx_tip))(jnp.asarray(qs, jnp.float32)))
  assert np.abs(tips - expected).max() < TOL
  np.testing.assert_allclose(tips, expected, atol=1e-4)


def test_model_contract(model):
  assert (model.nq, model.nv, model.nu, model.nmocap) == (7, 7, 7, 1)
  for i in range(7):
    joint = model.joint(f"joint{i + 1}")
    assert joint.qposadr[0] == i and joint.type[0] == mujoco.mjtJoint.mjJNT_HINGE
    np.testing.assert_array_equal(joint.axis, [0, 0, 1])
    np.testing.assert_allclose(joint.range, [JOINT_LOWER[i], JOINT_UPPER[i]])
    act = model.actuator(f"actuator{i + 1}")
    assert model.joint(act.trnid[0]).name == f"joint{i + 1}"
    np.testing.assert_allclose(act.ctrlrange, joint.range)
  np.testing.assert_allclose(model.key("home").qpos, HOME_QPOS)
  assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
  for name in ("overhead", "wrist"):
    assert model.camera(name).id >= 0
  target = model.geom("target_geom")
  assert model.body_mocapid[target.bodyid[0]] == 0
  assert target.contype[0] == target.conaffinity[0] == 0 and 0.03 <= target.size[0] <= 0.05
  rgba = model.mat_rgba[target.matid[0]] if target.matid[0] >= 0 else target.rgba
  assert rgba[1] > 2 * max(rgba[0], rgba[2]) and rgba[3] < 1  # green, see-through
  assert model.ngeom > 30 and model.nmesh == 0  # primitives only


# --- a user's menagerie directory --------------------------------------------------------
# A stand-in for mujoco_menagerie/franka_emika_panda written here (no download): same body
# names and frames, finger slide joints, a tendon + equality coupling them, an 8th actuator
# and a 9-dof keyframe, and mesh geoms under meshdir="assets".

_BOX_OBJ = "\n".join(
    [f"v {x} {y} {z}" for x in (-0.03, 0.03) for y in (-0.03, 0.03) for z in (-0.03, 0.03)]
    + ["f 1 2 4 3", "f 5 7 8 6", "f 1 5 6 2", "f 3 4 8 7", "f 1 3 7 5", "f 2 6 8 4"]) + "\n"

_CHAIN = [  # body, pos, quat, joint (name, range) -- Franka's frames as menagerie writes them
    ("link1", "0 0 0.333", "1 0 0 0", ("joint1", None)),
    ("link2", "0 0 0", "1 -1 0 0", ("joint2", "-1.7628 1.7628")),
    ("link3", "0 -0.316 0", "1 1 0 0", ("joint3", None)),
    ("link4", "0.0825 0 0", "1 1 0 0", ("joint4", "-3.0718 -0.0698")),
    ("link5", "-0.0825 0.384 0", "1 -1 0 0", ("joint5", None)),
    ("link6", "0 0 0", "1 1 0 0", ("joint6", "-0.0175 3.7525")),
    ("link7", "0.088 0 0", "1 1 0 0", ("joint7", None)),
    ("link8", "0 0 0.107", "1 0 0 0", None),
    ("hand", "0 0 0", "0.9238795 0 0 -0.3826834", None),
]


def _fake_menagerie_xml() -> str:
  opening, closing = [], []
  for name, pos, quat, joint in _CHAIN:
    body = f'<body name="{name}" pos="{pos}" quat="{quat}">'
    body += '<inertial mass="1" pos="0 0 0" diaginertia="0.01 0.01 0.01"/>'
    if joint:
      rng = f' range="{joint[1]}"' if joint[1] else ""
      body += f'<joint name="{joint[0]}"{rng}/>'
    opening.append(body + '<geom mesh="box" class="visual"/>')
    closing.append("</body>")
  fingers = "".join(
      f'<body name="{side}_finger" pos="0 0 0.0584"{quat}>'
      '<inertial mass="0.015" pos="0 0 0" diaginertia="2e-6 2e-6 1e-6"/>'
      f'<joint name="finger_joint{k}" class="finger"/><geom type="box" size="0.01 0.01 0.02"/>'
      "</body>"
      for k, side, quat in ((1, "left", ""), (2, "right", ' quat="0 0 0 1"')))
  return f"""<mujoco model="panda">
  <compiler angle="radian" meshdir="assets" autolimits="true"/>
  <option integrator="implicit"/>
  <default><default class="panda">
    <joint armature="0.1" damping="1" axis="0 0 1" range="-2.8973 2.8973"/>
    <general dyntype="none" biastype="affine" ctrlrange="-2.8973 2.8973"/>
    <default class="finger"><joint axis="0 1 0" type="slide" range="0 0.04"/></default>
    <default class="visual"><geom type="mesh" contype="0" conaffinity="0" group="2"/></default>
  </default></default>
  <asset><material class="panda" name="white" rgba="1 1 1 1"/>
    <mesh name="box" file="box.obj"/></asset>
  <worldbody><light name="top" pos="0 0 2"/>
    <body name="link0" childclass="panda"><geom mesh="box" material="white" class="visual"/>
      {"".join(opening)}{fingers}{"".join(closing)}
    </body>
  </worldbody>
  <tendon><fixed name="split"><joint joint="finger_joint1" coef="0.5"/>
    <joint joint="finger_joint2" coef="0.5"/></fixed></tendon>
  <equality><joint joint1="finger_joint1" joint2="finger_joint2"/></equality>
  <actuator>
    <general class="panda" name="actuator1" joint="joint1" gainprm="4500" biasprm="0 -4500 -450"/>
    <general class="panda" name="actuator8" tendon="split" ctrlrange="0 255" gainprm="0.01 0 0"
      biasprm="0 -100 -10"/>
  </actuator>
  <keyframe><key name="home" qpos="0 0 0 -1.57079 0 1.57079 -0.7853 0.04 0.04"/></keyframe>
</mujoco>
"""


@pytest.fixture()
def fake_menagerie(tmp_path: Path) -> Path:
  (tmp_path / "assets").mkdir()
  (tmp_path / "assets" / "box.obj").write_text(_BOX_OBJ)
  (tmp_path / "panda.xml").write_text(_fake_menagerie_xml())
  return tmp_path


def test_menagerie_arm_is_adapted_to_the_contract(fake_menagerie, model):
  adapted = load_mj_model(fake_menagerie)
  assert (adapted.nq, adapted.nv, adapted.nu, adapted.nmesh) == (7, 7, 7, 1)
  np.testing.assert_array_equal(adapted.actuator_gainprm, model.actuator_gainprm)
  assert adapted.opt.timestep == model.opt.timestep
  qs = _configs()[:5]
  tips, _ = _c_poses(adapted, qs)
  expected = np.array([dh_hand_and_fingertip(q)[1] for q in qs])
  np.testing.assert_allclose(tips, expected, atol=1e-4)


def test_menagerie_env_var_and_bad_paths(fake_menagerie, tmp_path, monkeypatch):
  monkeypatch.setenv(panda_model.MENAGERIE_ENV_VAR, str(fake_menagerie))
  assert load_mj_model().nmesh == 1
  missing = tmp_path / "no_such_dir"
  monkeypatch.setenv(panda_model.MENAGERIE_ENV_VAR, str(missing))
  with pytest.raises(PandaModelError, match="no_such_dir"):
    load_mj_model()
  empty = tmp_path / "empty"
  empty.mkdir()
  with pytest.raises(PandaModelError, match="panda.xml"):
    load_mj_model(empty)
