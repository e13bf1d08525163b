# The touchpad scene read live from the pad's ADC over USB serial (docs/serial-protocol.md):
# touch events out over the websocket; gaps also as `gap` events, and
# reconnects and counters on `status`. (`bioai2d process` over a recording of
# this scene leaves the gap events out: a replay has none.)
#
# No hardware? A stand-in device streams the simulator into a pseudo-terminal:
#   bioai2d emulate-device --link /tmp/bioai2d-pad &
#   bioai2d run configs/serial.yaml --set source.port=/tmp/bioai2d-pad
# The counts' scale and the sample rate default to the sensor profile's ADC
# (the packaged 24-bit, +-2.5 V, 10 kHz one; `sensor:` sets another), which is
# what the emulator sends by default; firmware with its own ADC sets `scale`.
nodes:
  source:
    plugin: serial
    params:
      port: /dev/serial/by-id/usb-BioAI2_pad-if00   # or usb: "VID:PID" (+ serial_number)
      mode: binary
      block: 0.01
  filter:
    plugin: bandpass
    inputs: {samples: source.samples}
  spikes:
    plugin: spike_detector
    inputs: {samples: filter.filtered}
    # mV-sized pulses on a ~10 uV front end: the noise-relative threshold decides (as configs/touchpad.yaml)
    params: {floor: 2.0e-5}
  locator:
    plugin: locator
    inputs: {spike: spikes.spike}
    # posterior mean around the ML fit (docs/locate.md): the most accurate method; ~0.1-0.5 ms per spike
    params: {method: bayes}
  ws:
    plugin: websocket
    inputs:
      events: [locator.touch, source.gap]
    params: {host: 127.0.0.1, port: 8765}
