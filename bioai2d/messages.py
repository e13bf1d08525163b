"""The typed messages that travel on the graph's edges.

Time inside the graph is the sample index: every message carries the index it
derives from and the sample rate, so that a replay gives the same events as the
live run whatever the block size or the replay speed. Seconds (``t``) appear
only when a message becomes an event for the outside world.

Messages are plain frozen dataclasses so that bridges (JSON lines, websocket,
MQTT) stay thin: ``to_event()`` is the one place a message becomes JSON.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np


def _finite(v: float) -> float | None:
    """JSON has no NaN/Inf: a non-finite float becomes null rather than invalid JSON."""
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True, slots=True)
class Message:
    """Base of all edge messages. ``index`` is a sample index at ``rate`` Hz."""

    topic: ClassVar[str] = "message"
    index: int
    rate: float

    @property
    def t(self) -> float:
        """Seconds since the start of the stream."""
        return self.index / self.rate

    def payload(self) -> dict[str, Any]:
        """Message-specific JSON fields (overridden by subclasses)."""
        return {}

    def to_event(self, topic: str | None = None) -> dict[str, Any]:
        """The JSON object published for this message: ``{"topic", "t", ...}``."""
        ev: dict[str, Any] = {"topic": topic or self.topic, "t": self.t}
        ev.update(self.payload())
        return ev


@dataclass(frozen=True, slots=True)
class SampleBlock(Message):
    """A block of samples: ``data`` is (n, channels) float64 volts, ``data[0]`` at ``index``.

    ``gap_before`` counts samples known to be missing just before this block
    (a serial gap); the index already jumps over them. ``railed``, if not
    None, is an (n, channels) bool mask of the raw samples that sat at the
    ADC's rail (set by the bandpass stage, which sees the raw samples; it is
    None when none did, so a clean stream carries nothing).
    """

    topic: ClassVar[str] = "samples"
    data: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    gap_before: int = 0
    railed: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.data.shape[0])

    @property
    def end(self) -> int:
        """Index one past the last sample."""
        return self.index + self.n

    def payload(self) -> dict[str, Any]:
        data = np.where(np.isfinite(self.data), self.data, 0.0)
        return {"rate": self.rate, "n": self.n, "data": data.tolist()}


@dataclass(frozen=True, slots=True)
class Spike(Message):
    """One valid pulse: coincident on the four channels, at sample ``index`` (its peak).

    ``amplitudes`` are the four channel amplitudes in volts (channel k = electrode
    E(k+1)): by default the matched-filter estimate over the whole pulse
    (bioai2d.dsp.spikes), in the units of the peak; ``snr`` is the sum at the
    peak sample over the noise of the sum (the detection statistic), ``noise``
    that noise (V). ``peak`` holds the channel values at the peak sample,
    ``channel_noise`` the noise sigma of each of ``amplitudes`` (V), and
    ``pulse_snr`` = |sum of amplitudes| / RMS of ``channel_noise``, the SNR that
    sets the position accuracy; ``misfit`` the matched filter's reduced chi^2
    (below ~1 for one pulse, far above for pulses of two places overlapping in
    time). The last four are empty/0 when unknown. ``railed`` lists the
    channels (0-3) whose raw samples sat at the ADC's rail around the pulse:
    their amplitudes are clipped (the locator treats them as saturated); the
    event carries ``railed`` only when it is not empty.
    """

    topic: ClassVar[str] = "spike"
    amplitudes: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    snr: float = 0.0
    noise: float = 0.0
    peak: tuple[float, ...] = ()
    channel_noise: tuple[float, ...] = ()
    pulse_snr: float = 0.0
    misfit: float = 0.0
    railed: tuple[int, ...] = ()

    def payload(self) -> dict[str, Any]:
        out = {
            "amplitudes": [_finite(a) for a in self.amplitudes],
            "snr": _finite(self.snr),
            "peak": [_finite(a) for a in self.peak],
            "channel_noise": [_finite(a) for a in self.channel_noise],
            "pulse_snr": _finite(self.pulse_snr),
            "misfit": _finite(self.misfit),
        }
        if self.railed:
            out["railed"] = list(self.railed)
        return out


@dataclass(frozen=True, slots=True)
class Touch(Message):
    """A located touch: position in mm in the pad frame, force in N, sigma in mm.

    ``flags`` names anything that makes the estimate doubtful (clipped onto the
    pad edge, low SNR, ...); an empty tuple means a clean estimate.

    ``sigma`` is the RMS of the two axes' standard errors; ``sigma_x``,
    ``sigma_y`` and ``cov_xy`` (mm^2) give the full 2x2 covariance of the
    estimate (bioai2d.locate). ``amplitude`` is the pulse's amplitude (the sum
    of the four channels, V), the quantity ``force`` is calibrated from;
    ``method`` the locator method that made the estimate. ``amplitudes`` and
    ``channel_noise`` (optional; not in the event) are the pulse's four
    amplitudes and their noise, V, for the tracker to combine a held press's
    pulses at the amplitude level.
    """

    topic: ClassVar[str] = "touch"
    x: float = 0.0
    y: float = 0.0
    force: float = 0.0
    sigma: float = 0.0
    snr: float = 0.0
    flags: tuple[str, ...] = ()
    sigma_x: float = 0.0
    sigma_y: float = 0.0
    cov_xy: float = 0.0
    amplitude: float = 0.0
    method: str = ""
    amplitudes: tuple[float, ...] = ()
    channel_noise: tuple[float, ...] = ()

    def payload(self) -> dict[str, Any]:
        return {
            "x": _finite(self.x),
            "y": _finite(self.y),
            "force": _finite(self.force),
            "sigma": _finite(self.sigma),
            "snr": _finite(self.snr),
            "flags": list(self.flags),
            "sigma_x": _finite(self.sigma_x),
            "sigma_y": _finite(self.sigma_y),
            "cov_xy": _finite(self.cov_xy),
            "amplitude": _finite(self.amplitude),
            "method": self.method,
        }


@dataclass(frozen=True, slots=True)
class Track(Message):
    """One finger's track (bioai2d.locate.tracker), published at each of its touches.

    ``id`` is stable for the finger's contact (1, 2, ... in order of
    confirmation); ``x, y`` (mm) the filtered position, ``vx, vy, speed`` (mm/s)
    from the positions, ``rate`` the track's pulse rate (1/s) and ``rate_speed``
    the speed that rate means on the inverted U (0 while unknown); ``n`` the
    touches so far, ``sigma`` (mm) the position's uncertainty. ``ended``: the
    last event of the track, at the index its quiet gap expired. ``held``: the
    finger is still; the position is the mean of its touches since it stopped.
    """

    topic: ClassVar[str] = "track"
    id: int = 0
    x: float = 0.0
    y: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    speed: float = 0.0
    rate_speed: float = 0.0
    pulse_rate: float = 0.0
    n: int = 0
    sigma: float = 0.0
    ended: bool = False
    held: bool = False

    def payload(self) -> dict[str, Any]:
        return {"id": self.id, "x": _finite(self.x), "y": _finite(self.y), "vx": _finite(self.vx),
                "vy": _finite(self.vy), "speed": _finite(self.speed), "rate_speed": _finite(self.rate_speed),
                "rate": _finite(self.pulse_rate), "n": self.n, "sigma": _finite(self.sigma), "ended": self.ended,
                "held": self.held}


@dataclass(frozen=True, slots=True)
class Swipe(Message):
    """A swipe of track ``id`` (Supp. Fig. 21): ``direction`` is right (+x, towards
    E2), left, up (+y, towards E4) or down; ``dx, dy`` (mm) its travel since
    ``start`` (a sample index), ``speed`` its mean speed (mm/s)."""

    topic: ClassVar[str] = "swipe"
    id: int = 0
    direction: str = ""
    dx: float = 0.0
    dy: float = 0.0
    speed: float = 0.0
    start: int = 0

    def payload(self) -> dict[str, Any]:
        return {"id": self.id, "direction": self.direction, "dx": _finite(self.dx), "dy": _finite(self.dy),
                "speed": _finite(self.speed), "t_start": self.start / self.rate}


@dataclass(frozen=True, slots=True)
class Status(Message):
    """Pipeline health, produced by the runtime (not by stages' ports).

    ``kind`` is e.g. ``started``, ``error``, ``restart``, ``reload``,
    ``reload_failed``, ``demand``; ``detail`` is JSON-ready.
    """

    topic: ClassVar[str] = "status"
    node: str = ""
    kind: str = ""
    detail: dict[str, Any] = field(default_factory=dict)
    wall: float = 0.0

    def payload(self) -> dict[str, Any]:
        return {"node": self.node, "kind": self.kind, "wall": self.wall, **self.detail}


@dataclass(frozen=True, slots=True)
class Classified(Message):
    """A classifier's verdict on one gesture episode (or one window of it).

    ``index`` is the episode's end (when the verdict could be made); ``start``
    its first sample. ``probs`` pairs every label with its probability (they
    sum to 1); ``label`` is the most probable. ``joint`` is the pair of the
    gesture and the emotion verdicts (e.g. ``"stroke/positive"``; the same on both
    events, never contradicting their labels) and ``joint_prob`` its probability. ``windows``: how many 1 s windows of evidence the
    verdict combines (the episode's and those of the earlier episodes of the same ongoing
    gesture; 0 = not stated).
    """

    topic: ClassVar[str] = "classified"
    label: str = ""
    probs: tuple[tuple[str, float], ...] = ()
    start: int = 0
    joint: str = ""
    joint_prob: float = 0.0
    windows: int = 0

    def payload(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "probs": {k: _finite(v) for k, v in self.probs},
            "t_start": self.start / self.rate,
            "joint": self.joint,
            "joint_prob": _finite(self.joint_prob),
            "windows": self.windows,
        }


@dataclass(frozen=True, slots=True)
class Gesture(Classified):
    """Which of the 8 gestures (touch, pat, stroke, slap, push, tickle, press, knock)."""

    topic: ClassVar[str] = "gesture"


@dataclass(frozen=True, slots=True)
class Emotion(Classified):
    """Which coarse emotion (positive, neutral, negative) the touch carries."""

    topic: ClassVar[str] = "emotion"


@dataclass(frozen=True, slots=True)
class Mood(Message):
    """The agent's reading of the owner's mood for one tactile cue, over the emotion topology.

    ``index`` is the cue's (the classifier verdict's) sample, ``start`` the
    episode's first; ``probs`` pairs sub-emotions (``bioai2d.agent.topology``)
    with probabilities summing to 1, most probable first; ``label`` is the top
    one and ``coarse`` its coarse emotion; ``valence``/``arousal`` are the
    expectations over ``probs`` in [-1, 1]. ``backend`` answered (``rules``,
    ``openai``, ...); ``cached``: from the agent's cache, no new request;
    ``fallback``: why the configured backend did not answer ("" if it did).
    ``latency`` is wall-clock seconds from the cue to this answer (metrics only).
    """

    topic: ClassVar[str] = "mood"
    start: int = 0
    label: str = ""
    coarse: str = ""
    probs: tuple[tuple[str, float], ...] = ()
    valence: float = 0.0
    arousal: float = 0.0
    gesture: str = ""
    emotion: str = ""
    backend: str = ""
    rationale: str = ""
    cached: bool = False
    fallback: str = ""
    latency: float = 0.0

    def payload(self) -> dict[str, Any]:
        return {
            "t_start": self.start / self.rate,
            "label": self.label,
            "coarse": self.coarse,
            "probs": {k: _finite(v) for k, v in self.probs},
            "valence": _finite(self.valence),
            "arousal": _finite(self.arousal),
            "gesture": self.gesture,
            "emotion": self.emotion,
            "backend": self.backend,
            "rationale": self.rationale,
            "cached": self.cached,
            "fallback": self.fallback,
            "latency": _finite(self.latency),
        }


@dataclass(frozen=True, slots=True)
class Action(Message):
    """The robot dog's response to one cue: an id of the action vocabulary and its components.

    ``id`` is ``motion.intensity.sound.approach`` (``bioai2d.agent.vocabulary``,
    documented in docs/agent.md); ``utterance`` what the dog "says" (for a
    speaker or a dashboard); ``mood`` the Mood label it answers.
    """

    topic: ClassVar[str] = "action"
    start: int = 0
    id: str = ""
    motion: str = ""
    intensity: str = ""
    sound: str = ""
    approach: str = ""
    utterance: str = ""
    mood: str = ""
    backend: str = ""

    def payload(self) -> dict[str, Any]:
        return {
            "t_start": self.start / self.rate,
            "id": self.id,
            "motion": self.motion,
            "intensity": self.intensity,
            "sound": self.sound,
            "approach": self.approach,
            "utterance": self.utterance,
            "mood": self.mood,
            "backend": self.backend,
        }


def encode_event(msg: Message, topic: str | None = None) -> str:
    """The one JSON encoding of an event (websocket frames and JSON lines alike)."""
    fast = _FAST.get(msg.__class__)
    if fast is not None:
        try:
            line = fast(msg, topic or msg.topic)
        except Exception:  # (anything unusual: the general path decides, and raises)
            line = None
        if line is not None:
            return line
    return json.dumps(msg.to_event(topic), separators=(",", ":"), allow_nan=False)


# Fast paths of encode_event for the per-pulse topics (touch, track, swipe: a
# JSON-lines sink spent ~9 us an event building the dict and walking it in
# json.dumps). Each writes the very string json.dumps gives for to_event(): the
# same keys in the same order, floats by float.__repr__ (json's own: shortest
# round-trip), strings by json's encode_basestring_ascii, non-finite payload
# floats as null (_finite). Anything else (a non-finite t, a flag that is not a
# str, an id that is a bool or a numpy integer) raises inside and takes the
# general path, so the output never differs (tests/test_jsonl.py compares them).
# Only exact classes are listed: a subclass may override payload().
_fr = float.__repr__
_js = json.encoder.encode_basestring_ascii
_isfinite = math.isfinite


def _num(v: Any) -> str:
    v = float(v)
    return _fr(v) if _isfinite(v) else "null"


def _int(v: Any) -> str:
    if v.__class__ is not int:
        raise TypeError("not an int")  # (a bool or a numpy integer: the general path)
    return int.__repr__(v)


def _bool(v: Any) -> str:
    if v is True:
        return "true"
    if v is False:
        return "false"
    raise TypeError("not a bool")


def _time(v: Any) -> str:
    if not _isfinite(v):
        raise ValueError("non-finite time")  # (json.dumps refuses it: so must we)
    return _fr(v)


def _str(v: Any) -> str:
    if not isinstance(v, str):
        raise TypeError("not a str")
    return _js(v)


def _encode_touch(m: Touch, topic: str) -> str:
    flags = m.flags
    fl = "[" + ",".join([_str(f) for f in flags]) + "]" if flags else "[]"
    return (f'{{"topic":{_str(topic)},"t":{_time(m.index / m.rate)},"x":{_num(m.x)},"y":{_num(m.y)},'
            f'"force":{_num(m.force)},"sigma":{_num(m.sigma)},"snr":{_num(m.snr)},"flags":{fl},'
            f'"sigma_x":{_num(m.sigma_x)},"sigma_y":{_num(m.sigma_y)},"cov_xy":{_num(m.cov_xy)},'
            f'"amplitude":{_num(m.amplitude)},"method":{_str(m.method)}}}')


def _encode_track(m: Track, topic: str) -> str:
    return (f'{{"topic":{_str(topic)},"t":{_time(m.index / m.rate)},"id":{_int(m.id)},"x":{_num(m.x)},'
            f'"y":{_num(m.y)},"vx":{_num(m.vx)},"vy":{_num(m.vy)},"speed":{_num(m.speed)},'
            f'"rate_speed":{_num(m.rate_speed)},"rate":{_num(m.pulse_rate)},"n":{_int(m.n)},'
            f'"sigma":{_num(m.sigma)},"ended":{_bool(m.ended)},"held":{_bool(m.held)}}}')


def _encode_swipe(m: Swipe, topic: str) -> str:
    return (f'{{"topic":{_str(topic)},"t":{_time(m.index / m.rate)},"id":{_int(m.id)},'
            f'"direction":{_str(m.direction)},"dx":{_num(m.dx)},"dy":{_num(m.dy)},"speed":{_num(m.speed)},'
            f'"t_start":{_time(m.start / m.rate)}}}')


_FAST: dict[type, Any] = {Touch: _encode_touch, Track: _encode_track, Swipe: _encode_swipe}


def _maker(cls: type) -> Any:
    """A constructor of ``cls`` (a frozen, slotted message dataclass without
    ``__post_init__``) taking every field, by name or in order, no defaults: the
    same object as ``cls(...)``, its slots set through their descriptors instead
    of the frozen ``__init__``'s ``object.__setattr__`` per field (~1.3 of 2.5 us
    for a Touch; the locator and the tracker make one per pulse)."""
    from dataclasses import fields

    names = [f.name for f in fields(cls)]
    ns: dict[str, Any] = {"_new": object.__new__, "_cls": cls}
    for n in names:
        desc = next(k.__dict__[n] for k in cls.__mro__ if n in k.__dict__)
        ns[f"_set_{n}"] = desc.__set__
    body = "".join(f"    _set_{n}(o, {n})\n" for n in names)
    exec(f"def make({', '.join(names)}):\n    o = _new(_cls)\n{body}    return o\n", ns)
    make = ns["make"]
    make.__doc__ = f"``{cls.__name__}(...)`` with every field given (see :func:`_maker`)."
    return make


#: fast constructors (every field required) of the per-pulse messages
new_touch = _maker(Touch)
new_track = _maker(Track)


@dataclass(frozen=True, slots=True)
class Gap(Message):
    """Samples known to be missing from a stream: ``missing`` samples from index ``at``.

    ``index`` is where the stream resumes (``at + missing``; the block starting
    there has ``gap_before == missing``): a gap is known only once the next
    sample arrives. ``reason``: ``seq`` (sequence numbers skipped: corrupt or
    lost frames), ``reconnect`` (the device was away), ``reset`` (the device's
    counter jumped), ``overrun`` (the graph fell too far behind the device).
    ``exact`` is False when the count was estimated from the wall clock.
    """

    topic: ClassVar[str] = "gap"
    missing: int = 0
    at: int = 0
    reason: str = ""
    exact: bool = True

    def payload(self) -> dict[str, Any]:
        return {
            "at": self.at / self.rate,
            "missing": self.missing,
            "duration": self.missing / self.rate,
            "reason": self.reason,
            "exact": self.exact,
        }


@dataclass(frozen=True, slots=True)
class Scope(Message):
    """A min/max envelope of the (filtered) samples for display (``bioai2d.dsp.scope``).

    Bin ``k`` of this message spans samples ``index + k * bin_len`` onwards;
    ``lo``/``hi`` are (bins, channels) volts. On the wire the values are
    integers in units of ``unit`` volts, channel-major (``lo[c][k]``), which
    keeps a frame a few hundred bytes.
    """

    topic: ClassVar[str] = "scope"
    bin_len: int = 1
    lo: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    hi: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    unit: float = 1.0e-7

    def payload(self) -> dict[str, Any]:
        def ints(a: np.ndarray) -> list[list[int]]:
            q = np.rint(np.clip(np.nan_to_num(a, nan=0.0) / self.unit, -1e15, 1e15)).astype(np.int64)
            return q.T.tolist()

        return {"dt": self.bin_len / self.rate, "n": int(self.lo.shape[0]), "unit": self.unit,
                "lo": ints(self.lo), "hi": ints(self.hi)}
