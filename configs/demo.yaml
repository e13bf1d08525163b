# The demo scene: runs with no hardware and no generated file.
#
# The `simulator` source plays scenarios/demo.yaml (one participant running
# through the eight gestures, a two-finger stroke among them) on the scene's
# sensor profile (the packaged default: no `sensor:` key), in real time and in
# a loop, each pass a fresh take. Clients connect to ws://127.0.0.1:8765 and
# subscribe to touch, track, swipe, spike, neuron, scope, gesture, emotion,
# mood, action or status events; a browser opens the dashboard at
# http://127.0.0.1:8765/dashboard/ (docs/dashboard.md).
#
# Every stage runs only while some client wants one of its outputs: with
# nobody connected only the source runs; the classifier and the agent start
# when a client (the dashboard's gesture or agent panel) subscribes to
# gesture, emotion, mood or action, the scope when one subscribes to scope.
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
  scope:
    # The dashboard's scope: a min/max envelope of the filtered signal at
    # ~150 points/s/channel, one event per 0.1 s (docs/dashboard.md).
    plugin: scope
    inputs: {samples: filter.filtered}
  classifier:
    # Gesture and emotion (docs/classifier.md), off the event loop, on the packaged model.
    plugin: classifier
    inputs: {samples: filter.filtered}
    params: {threads: 1}
  agent:
    # The owner's mood and the robot dog's response (docs/agent.md), embedded
    # deterministic rules: no network.
    plugin: agent
    inputs: {gesture: classifier.gesture, emotion: classifier.emotion}
    params: {backend: rules, context_file: contexts/home_from_work.yaml}
  lif:
    # Supp. Note 2's leaky integrate-and-fire neuron on the pad's current (runs
    # only while a client subscribes to `neuron`).
    plugin: lif
    inputs: {samples: filter.filtered}
  ws:
    plugin: websocket
    inputs:
      events: [locator.touch, tracker.track, tracker.swipe, spikes.spike, lif.neuron, scope.scope,
               classifier.gesture, classifier.emotion, agent.mood, agent.action]
    params:
      host: 127.0.0.1
      port: 8765
      dashboard: true    # GET http://127.0.0.1:8765/dashboard/ (off unless asked for)
      # Browser pages from elsewhere (any site a local browser opens) may not
      # read the stream; the dashboard's own origin may.
      allowed_origins: ["http://127.0.0.1:*", "http://localhost:*", "http://[::1]:*"]
runtime:
  stats_interval: 2.0    # the dashboard's health panel: per-stage figures every 2 s
