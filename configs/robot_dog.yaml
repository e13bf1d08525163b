# The robot dog scene (issue 6): touches in, the owner's mood and the dog's
# response out, over the websocket (topics: touch, mood, action, status).
#
#   source -> filter -> spikes -> locator ----------------------------> ws (touch)
#               |
#               +-> classifier -> agent ------------------------------> ws (mood, action)
#
# The classifier (docs/classifier.md) finds the touch episodes in the
# filtered samples (with the spike settings its model was trained with),
# turns each 1 s window into a CWT image with the spike frequency and force
# painted in, and runs the packaged ONNX model (trained on simulated data) off
# the event loop; it runs only while a client subscribes to mood or action
# (the agent is its only consumer). `--set classifier.model=my.onnx` for a
# model of your own (`bioai2d train`).
#
# The agent's backend is the embedded `rules` (deterministic, no network).
# For an LLM, any OpenAI-compatible server:
#     bioai2d run configs/robot_dog.yaml --set agent.backend=openai
# with OPENAI_API_KEY (and OPENAI_BASE_URL / OPENAI_MODEL) in the environment;
# for a local llama.cpp / Ollama server without a key see backends.openai below.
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
  locator:
    plugin: locator
    inputs: {spike: spikes.spike}
    # Here the touches are for display: the dog acts on gesture and emotion, so
    # maximum likelihood (34 us per spike, 3.8 mm RMSE over the pad at SNR 300)
    # rather than bayes (120 us, 3.1 mm, most of the difference at the rim):
    # the scene runs at 72-80x real time against 62-63x (bench scenes, one run).
    # --set locator.method=bayes for the most accurate positions (docs/locate.md).
    params: {method: ml}
  classifier:
    plugin: classifier
    inputs: {samples: filter.filtered}
    params:
      model: null      # the packaged model; a path (relative to this file) for your own
      threads: 1       # onnxruntime intra-op threads
  agent:
    plugin: agent
    # The agent never holds the classifier up: its process() only decides,
    # the LLM call runs on the agent's own task, and at most one request waits.
    inputs: {gesture: classifier.gesture, emotion: classifier.emotion}
    params:
      backend: rules
      context_file: contexts/home_from_work.yaml
      backends:
        openai:
          # base_url: http://127.0.0.1:8080/v1   # llama.cpp; Ollama: http://127.0.0.1:11434/v1
          # require_api_key: false                # local servers take no key
          timeout_s: 10
          retries: 2
      policy:
        debounce_s: 0.25
        max_per_minute: 20
        max_per_session: 1000
  ws:
    plugin: websocket
    inputs:
      events: [locator.touch, agent.mood, agent.action]
    params: {host: 127.0.0.1, port: 8765}
