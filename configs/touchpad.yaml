# The touchpad scene: publishes touch, swipe and track events (no spikes, no
# classifier), so everything a touchpad does not need is never computed.
# Live it plays the simulated pad below; `bioai2d process configs/touchpad.yaml
# --input REC --out EVENTS.jsonl` runs the same graph over any recording.
nodes:
  source:
    # the pad simulated (scenarios/demo.yaml, as configs/demo.yaml), so the scene
    # runs from a fresh clone; for a recording: plugin: replay, params: {path: REC, loop: true}
    plugin: simulator
    params:
      scenario: ../scenarios/demo.yaml
      speed: 1.0
      loop: true
      block: 0.01
  filter:
    plugin: bandpass
    inputs: {samples: source.samples}
  spikes:
    plugin: spike_detector
    inputs: {samples: filter.filtered}
    # The pad's pulses are mV-sized (Supp. Table 2 through R_ex = 1 MOhm) on a
    # front end with ~10 uV of noise: the noise-relative threshold decides, not a 1 mV floor.
    params: {floor: 2.0e-5}
  locator:
    plugin: locator
    inputs: {spike: spikes.spike}
    # maximum likelihood on the profile's film model (bioai2d.locate); a pad whose
    # film is not the profile's (a drop-cast one) takes a calibration from
    # `bioai2d calibrate`: --set locator.calibration=CAL
    params: {method: ml}
  tracker:
    # finger tracks (stable ids, speed) and swipes left/right/up/down (Supp. Fig. 21)
    plugin: tracker
    inputs: {touch: locator.touch}
  ws:
    plugin: websocket
    inputs:
      events: [locator.touch, tracker.swipe, tracker.track]
    params: {host: 127.0.0.1, port: 8765}
