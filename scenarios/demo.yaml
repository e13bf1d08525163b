# The demo session (configs/demo.yaml plays it in a loop, a fresh take each pass):
# one participant runs through the eight gestures, with a two-finger stroke
# (Supp. Fig. 19), in the centre of the pad where the ratio locator is most
# accurate. `bioai2d simulate --scenario scenarios/demo.yaml --out data/demo.csv`
# writes the same as a recording with its ground truth.
version: 1
name: demo
seed: 7
region: [25, 25, 75, 75]
participants:
  count: 1
session:
  - rest: 1.0
  - {gesture: touch, emotion: positive, duration: 4}
  - rest: 0.5
  - {gesture: stroke, emotion: positive, duration: 6}
  - rest: 0.5
  - {gesture: stroke, emotion: neutral, duration: 5, fingers: 2}
  - rest: 0.5
  - {gesture: pat, emotion: neutral, duration: 3}
  - rest: 0.5
  - {gesture: press, emotion: neutral, duration: 4}
  - rest: 0.5
  - {gesture: tickle, emotion: positive, duration: 3}
  - rest: 0.5
  - {gesture: knock, emotion: neutral, duration: 3}
  - rest: 0.5
  - {gesture: push, emotion: negative, duration: 4}
  - rest: 0.5
  - {gesture: slap, emotion: negative, duration: 3}
  - rest: 1.0
