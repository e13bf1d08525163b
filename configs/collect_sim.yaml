# A dry run of enrolment without a pad: `bioai2d collect configs/collect_sim.yaml
# --participant P01 --out enrol/` (docs/classifier.md, "Enrolment").
#
# The simulator plays the idle pad (scenarios/idle.yaml) in a loop, and
# `bioai2d collect` has it perform each gesture it prompts for, as the
# participant P01 of that scenario (another id: a participant of average
# force, speed and rhythm). `--set source.speed=10` runs the session ten times
# faster than real time. The dashboard (http://127.0.0.1:8765/dashboard/)
# shows the prompts above the pad. For your own pad, run the same command on
# configs/serial.yaml (or your scene): its source is then the pad.
nodes:
  source:
    plugin: simulator
    params:
      scenario: ../scenarios/idle.yaml
      speed: 1.0
      loop: true
      block: 0.01
  filter:
    plugin: bandpass
    inputs: {samples: source.samples}
  spikes:
    plugin: spike_detector
    inputs: {samples: filter.filtered}
    params: {floor: 2.0e-5}
  locator:
    plugin: locator
    inputs: {spike: spikes.spike}
    params: {method: ml}
  ws:
    plugin: websocket
    inputs:
      events: [locator.touch]
    params:
      host: 127.0.0.1
      port: 8765
      dashboard: true
      allowed_origins: ["http://127.0.0.1:*", "http://localhost:*", "http://[::1]:*"]
