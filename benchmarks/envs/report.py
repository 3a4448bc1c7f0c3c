"""Joins the Rust and dm_control measurements of the envs benchmark into a table, ratios,
and the final `RESULT envs ...` line."""
import json
import sys


def load(path):
  """Per task, the best value of every rate over the rounds (ratios recomputed)."""
  out = {}
  with open(path) as f:
    for line in f:
      if line.startswith('{'):
        row = json.loads(line)
        best = out.setdefault(row['task'], {})
        for k, v in row.items():
          if isinstance(v, float):
            best[k] = max(best.get(k, v), v)
          else:
            best[k] = v
  for row in out.values():
    if 'bare_steps_per_s' in row:
      row['env_over_bare'] = row['env_steps_per_s'] / row['bare_steps_per_s']
    if 'agent_steps_per_s_repeat8' in row:
      row['repeat8_speedup'] = row['agent_steps_per_s_repeat8'] / row['agent_steps_per_s_repeat8_every_frame']
  return out


def main():
  rust, dm = load(sys.argv[1]), load(sys.argv[2])
  cols = ('task', 'env/s', 'bare/s', 'env/bare', 'physics/s', 'frames/s', 'dm env/s', 'x dm',
          'no-px/s', 'dm no-px/s', 'x dm', 'default/s', 'dm default/s', 'x dm',
          'repeat 8 agent/s', 'x every frame')
  print(' | '.join(cols))
  ratios = {'env_over_bare': [], 'pixels_vs_dm': [], 'no_pixels_vs_dm': [], 'default_vs_dm': [],
            'repeat8_speedup': []}
  fields = []
  for task, r in rust.items():
    d = dm.get(task)
    px = r['env_steps_per_s'] / d['env_steps_per_s'] if d else float('nan')
    npx = r['env_steps_per_s_no_pixels'] / d['env_steps_per_s_no_pixels'] if d else float('nan')
    dft = r['env_steps_per_s_dm_settings'] / d['env_steps_per_s_dm_settings'] if d else float('nan')
    ratios['env_over_bare'].append(r['env_over_bare'])
    ratios['repeat8_speedup'].append(r['repeat8_speedup'])
    if d:
      ratios['pixels_vs_dm'].append(px)
      ratios['no_pixels_vs_dm'].append(npx)
      ratios['default_vs_dm'].append(dft)
    print(' | '.join([task, f"{r['env_steps_per_s']:.0f}", f"{r['bare_steps_per_s']:.0f}",
                      f"{r['env_over_bare']:.2f}", f"{r['physics_steps_per_s']:.0f}",
                      f"{r['frames_per_s']:.0f}",
                      f"{d['env_steps_per_s']:.0f}" if d else '-', f'{px:.2f}',
                      f"{r['env_steps_per_s_no_pixels']:.0f}",
                      f"{d['env_steps_per_s_no_pixels']:.0f}" if d else '-', f'{npx:.2f}',
                      f"{r['env_steps_per_s_dm_settings']:.1f}",
                      f"{d['env_steps_per_s_dm_settings']:.1f}" if d else '-', f'{dft:.2f}',
                      f"{r['agent_steps_per_s_repeat8']:.0f}", f"{r['repeat8_speedup']:.2f}"]))
    short = task.split('/', 1)[1].replace('-', '_')
    fields.append(f"{short}_env_sps={r['env_steps_per_s']:.0f}")
    fields.append(f"{short}_vs_dm={px:.2f}")
  mins = {k: (min(v) if v else float('nan')) for k, v in ratios.items()}
  ok = (mins['env_over_bare'] >= 0.9 and mins['pixels_vs_dm'] >= 1.2 and mins['no_pixels_vs_dm'] >= 2.0)
  print(f"floors: env/bare >= 0.9 (min {mins['env_over_bare']:.2f}), pixels vs dm_control >= 1.2 "
        f"(min {mins['pixels_vs_dm']:.2f}), no pixels vs dm_control >= 2 (min {mins['no_pixels_vs_dm']:.2f}); "
        f"at each side's default settings min {mins['default_vs_dm']:.2f}; action repeat 8 with only the "
        f"seen frame rendered vs every inner frame: min {mins['repeat8_speedup']:.2f}x")
  print('RESULT envs ' + ' '.join(
      [f"env_over_bare_min={mins['env_over_bare']:.2f}", f"pixels_vs_dm_min={mins['pixels_vs_dm']:.2f}",
       f"no_pixels_vs_dm_min={mins['no_pixels_vs_dm']:.2f}", f"default_vs_dm_min={mins['default_vs_dm']:.2f}",
       f"repeat8_speedup_min={mins['repeat8_speedup']:.2f}",
       f"floors_met={'yes' if ok else 'no'}"] + fields))


if __name__ == '__main__':
  main()
