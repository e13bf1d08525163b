# The demo scene: runs with no hardware and no generated file.
#
# The `simulator` source plays scenarios/demo.yaml (one participant running
# through the eight gestures, a two-finger stroke among them) on the scene's
# sensor profile (the packaged default: no `sensor:` key), in real time and in
# a loop, each pass a fresh take. Clients connect to ws://127.0.0.1:8765 and
# subscribe to touch, track, swipe, spike, neuron or status events.
nodes:
  source:
    plugin: simulator
    params:
      scenario: ../scenarios/demo.yaml
      speed: 1.0
      loop: true
      block: 0.01
  filter:
    plugin: bandpass
    inputs: {samples: source.samples}
    params: {low: 50.0, high: 600.0, order: 4}
  spikes:
    plugin: spike_detector
    inputs: {samples: filter.filtered}
    # The pad's pulses are mV-sized (Supp. Table 2 through R_ex = 1 MOhm) on a
    # front end with ~10 uV of noise: the noise-relative threshold decides, not a 1 mV floor.
    params: {floor: 2.0e-5}
  locator:
    plugin: locator
    inputs: {spike: spikes.spike}
    params: {method: ml}
  tracker:
    plugin: tracker
    inputs: {touch: locator.touch}
  lif:
    # Supp. Note 2's leaky integrate-and-fire neuron on the pad's current (runs
    # only while a client subscribes to `neuron`).
    plugin: lif
    inputs: {samples: filter.filtered}
  ws:
    plugin: websocket
    inputs:
      events: [locator.touch, tracker.track, tracker.swipe, spikes.spike, lif.neuron]
    params: {host: 127.0.0.1, port: 8765}
