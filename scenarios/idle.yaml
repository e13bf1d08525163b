# The pad left alone: noise and hum only. `configs/collect_sim.yaml` plays it in
# a loop, and `bioai2d collect` adds each prompted gesture on cue (the simulator
# playing the participant), so an enrolment can be tried without a pad.
version: 1
name: idle
seed: 11
participants:
  count: 1
session:
  - rest: 60.0
