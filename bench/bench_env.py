"""Env throughput: control steps/s of the jitted, vmapped FrankaReach step.

Runs `--steps` control steps inside one jitted `lax.scan` per batch size (compile timed
separately), with random actions, and prints a short table last.

  python bench/bench_env.py --batch-sizes 1024,4096,16384 --steps 200 --out runs/bench_env.json
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

import mjx_octo  # noqa: F401  (installs the JAX compat shim)
from mjx_octo.envs import FrankaReach


def bench(env: FrankaReach, batch: int, steps: int, seed: int = 0) -> dict:
  reset = jax.jit(jax.vmap(env.reset))

  @jax.jit
  def run(state, key):
    def body(carry, k):
      s = carry
      a = jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0)
      s = jax.vmap(env.step)(s, a)
      return s, s.reward.sum()
    state, rewards = jax.lax.scan(body, state, jax.random.split(key, steps))
    return state, rewards.sum()

  keys = jax.random.split(jax.random.PRNGKey(seed), batch)
  state = reset(keys)
  jax.block_until_ready(state)
  t0 = time.perf_counter()
  out = run(state, jax.random.PRNGKey(1))
  jax.block_until_ready(out)
  compile_s = time.perf_counter() - t0
  times = []
  for i in range(3):
    t0 = time.perf_counter()
    out = run(out[0], jax.random.PRNGKey(2 + i))
    jax.block_until_ready(out)
    times.append(time.perf_counter() - t0)
  best = sorted(times)[len(times) // 2]
  return {"batch": batch, "steps": steps, "compile_plus_first_s": compile_s,
          "median_s": best, "control_steps_per_s": batch * steps / best}


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__)
  p.add_argument("--batch-sizes", default="1024,4096,16384")
  p.add_argument("--steps", type=int, default=200)
  p.add_argument("--out", default="")
  args = p.parse_args()
  env = FrankaReach()
  rows = [bench(env, int(b), args.steps) for b in args.batch_sizes.split(",")]
  info = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
          "jax": jax.__version__, "rows": rows}
  if args.out:
    with open(args.out, "w") as f:
      json.dump(info, f, indent=2)
  print(f"\nFrankaReach vmapped step on {info['device']} ({info['backend']}), jax {info['jax']}")
  print(f"{'batch':>8} {'steps':>6} {'compile+1st s':>14} {'run s':>8} {'ctrl steps/s':>14}")
  for r in rows:
    print(f"{r['batch']:>8} {r['steps']:>6} {r['compile_plus_first_s']:>14.2f} "
          f"{r['median_s']:>8.3f} {r['control_steps_per_s']:>14,.0f}")


if __name__ == "__main__":
  main()
