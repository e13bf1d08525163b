# The demo scene: runs with no hardware.
#
# It replays data/demo.csv in a loop at real time, a recording with known
# touches that scripts/make_demo_recording.py generates from the film model
# (run it once; the README's demo command does). Clients connect to
# ws://127.0.0.1:8765 and subscribe to touch, spike or status events.
nodes:
  source:
    plugin: replay
    params:
      path: ../data/demo.csv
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
  locator:
    plugin: locator
    inputs: {spike: spikes.spike}
    params: {method: ratio}
  ws:
    plugin: websocket
    inputs:
      events: [locator.touch, spikes.spike]
    params: {host: 127.0.0.1, port: 8765}
