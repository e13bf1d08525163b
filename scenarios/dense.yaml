# Dense and overlapping trains on the fast-recovering pad (bioai2d/profiles/dense.yaml):
# fast one-finger strokes (a negative stroke runs at 120-300 mm/s), two-finger strokes
# whose hairs fire out of step, and tickles with two and three fingers.
# `bioai2d simulate --scenario scenarios/dense.yaml --out dense.mcap` (the profile is
# the scenario's own), then `bioai2d process configs/touchpad.yaml --input dense.mcap
# --out events.jsonl --set spikes.method=train`.
version: 1
name: dense
seed: 11
profile: dense            # the packaged fast-recovering pad (bioai2d/profiles/dense.yaml)
region: [20, 20, 80, 80]
participants:
  count: 1
session:
  - rest: 1.0
  - {gesture: stroke, emotion: positive, duration: 4}
  - rest: 0.5
  - {gesture: stroke, emotion: negative, duration: 4}
  - rest: 0.5
  - {gesture: stroke, emotion: neutral, duration: 4, fingers: 2}
  - rest: 0.5
  - {gesture: stroke, emotion: negative, duration: 4, fingers: 2}
  - rest: 0.5
  - {gesture: tickle, emotion: positive, duration: 3, fingers: 2}
  - rest: 0.5
  - {gesture: tickle, emotion: negative, duration: 3, fingers: 3}
  - rest: 1.0
