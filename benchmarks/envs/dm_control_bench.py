"""dm_control's own environments, timed like actor/examples/env_bench.rs (one JSON line per task).

Per task: env steps/s without rendering; with an 84x84 frame per step from the task's camera
(Physics.render through EGL) at the fast settings mmrl uses (shadowsize 0, reflectance 0,
offsamples 0, applied to the model before the rendering context exists); and at dm_control's
own settings. Usage: dm_control_bench.py SECONDS TASK... (TASK as dmc/<domain>-<task>).
"""
import json
import sys
import time

import numpy as np
from dm_control import suite


def make(name):
  domain, task = name.split('/', 1)[1].rsplit('-', 1)
  return suite.load(domain, task, task_kwargs={'random': 0})


def rate(env, seconds, render=None):
  spec = env.action_spec()
  rng = np.random.RandomState(0)
  env.reset()
  for _ in range(3):
    env.step(rng.uniform(spec.minimum, spec.maximum))
    if render:
      render()
  n = 0
  start = time.perf_counter()
  while time.perf_counter() - start < seconds or n < 5:
    ts = env.step(rng.uniform(spec.minimum, spec.maximum))
    if render:
      render()
    if ts.last():
      env.reset()
    n += 1
  return n / (time.perf_counter() - start)


def main():
  seconds = float(sys.argv[1])
  for name in sys.argv[2:]:
    if name.startswith('jaco/'):
      continue  # MERL's Jaco tasks have no twin in dm_control: the Rust side runs alone.
    camera = 2 if 'quadruped' in name else 0
    env = make(name)
    no_pixels = rate(env, seconds)
    env = make(name)
    m = env.physics.model
    m.vis.quality.shadowsize = 0
    m.vis.quality.offsamples = 0
    m.mat_reflectance[:] = 0
    fast = rate(env, seconds, lambda: env.physics.render(84, 84, camera_id=camera))
    env2 = make(name)
    default = rate(env2, seconds / 2, lambda: env2.physics.render(84, 84, camera_id=camera))
    print(json.dumps({'task': name, 'env_steps_per_s': fast, 'env_steps_per_s_no_pixels': no_pixels,
                      'env_steps_per_s_dm_settings': default}), flush=True)


if __name__ == '__main__':
  main()
