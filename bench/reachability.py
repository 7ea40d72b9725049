"""Is every FrankaReach target reachable? Measures the target zone against the arm (CPU, C MuJoCo).

1. Targets drawn uniformly in the zone are solved by damped-least-squares IK on the fingertip
   position, starting from HOME_QPOS and respecting joint limits: the fraction that get within
   SUCCESS_DIST (and within 1 cm). Starting from home is the RL situation; a failure here
   means a target a policy would have to reconfigure the arm for, or cannot reach at all.
2. Joint configurations drawn uniformly within the limits: the fraction whose fingertip lands
   in the zone (how much of joint space exploration lands near targets).

  python bench/reachability.py --num-targets 2000 --num-configs 20000 --out /tmp/reach.json
"""

from __future__ import annotations

import argparse
import json
import time

import mujoco
import numpy as np

from mjx_octo.envs import franka_reach as fr
from mjx_octo.envs import panda_model


def solve_ik(model: mujoco.MjModel, data: mujoco.MjData, target: np.ndarray, q0: np.ndarray,
             iters: int = 300, damping: float = 0.05, max_step: float = 0.2) -> np.ndarray:
  """Fingertip-position IK by damped least squares; returns the final joint vector."""
  site = model.site(panda_model.FINGERTIP_SITE).id
  lower, upper = model.jnt_range[:, 0], model.jnt_range[:, 1]
  jac = np.zeros((3, model.nv))
  q = q0.copy()
  for _ in range(iters):
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    err = target - data.site_xpos[site]
    if np.linalg.norm(err) < 1e-3:
      break
    mujoco.mj_jacSite(model, data, jac, None, site)
    dq = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(3), err)
    scale = np.abs(dq).max() / max_step
    q = np.clip(q + (dq / scale if scale > 1 else dq), lower, upper)
  return q


def fingertip_at(model: mujoco.MjModel, data: mujoco.MjData, q: np.ndarray) -> np.ndarray:
  data.qpos[:] = q
  mujoco.mj_kinematics(model, data)
  return data.site_xpos[model.site(panda_model.FINGERTIP_SITE).id].copy()


def measure(num_targets: int, num_configs: int, seed: int, low: np.ndarray, high: np.ndarray,
            menagerie_dir: str | None = None) -> dict:
  model = panda_model.load_mj_model(menagerie_dir)
  data = mujoco.MjData(model)
  rng = np.random.default_rng(seed)
  home = panda_model.HOME_QPOS

  t0 = time.time()
  targets = rng.uniform(low, high, size=(num_targets, 3))
  errors = np.array([np.linalg.norm(fingertip_at(model, data, solve_ik(model, data, t, home)) - t)
                     for t in targets])
  ik_seconds = time.time() - t0
  worst = int(np.argmax(errors))

  lower, upper = model.jnt_range[:, 0], model.jnt_range[:, 1]
  qs = rng.uniform(lower, upper, size=(num_configs, model.nq))
  tips = np.array([fingertip_at(model, data, q) for q in qs])
  in_zone = np.all((tips >= low) & (tips <= high), axis=1)
  home_tip = fingertip_at(model, data, home)
  return {
      "zone_low": low.tolist(), "zone_high": high.tolist(), "seed": seed,
      "home_fingertip": home_tip.round(4).tolist(),
      "ik_num_targets": num_targets,
      "ik_reached_frac_5cm": float(np.mean(errors < fr.SUCCESS_DIST)),
      "ik_reached_frac_1cm": float(np.mean(errors < 0.01)),
      "ik_error_p99_m": float(np.quantile(errors, 0.99)),
      "ik_worst_error_m": float(errors[worst]), "ik_worst_target": targets[worst].round(3).tolist(),
      "ik_seconds": round(ik_seconds, 2),
      "random_configs": num_configs,
      "random_config_in_zone_frac": float(np.mean(in_zone)),
      "random_config_fingertip_z_range": [float(tips[:, 2].min()), float(tips[:, 2].max())],
  }


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--num-targets", type=int, default=2000)
  parser.add_argument("--num-configs", type=int, default=20000)
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--low", type=float, nargs=3, default=list(fr.TARGET_LOW),
                      help="zone lower corner x y z (default: FrankaReach's zone)")
  parser.add_argument("--high", type=float, nargs=3, default=list(fr.TARGET_HIGH))
  parser.add_argument("--menagerie-dir", default=None)
  parser.add_argument("--out", default=None, help="also write the result as JSON here")
  args = parser.parse_args()
  result = measure(args.num_targets, args.num_configs, args.seed, np.array(args.low),
                   np.array(args.high), args.menagerie_dir)
  print(json.dumps(result, indent=2))
  if args.out:
    from mjx_octo.config import write_json
    write_json(args.out, result)


if __name__ == "__main__":
  main()
