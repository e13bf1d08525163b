"""Gesture episodes from the spike stream, cut into the classifier's windows: a pure kernel.

An **episode** opens at a spike when none is open and closes once ``gap``
samples have passed with no spike (the pad's quiet between gestures: a
stroke's pauses are < 1 s, the protocol leaves >= 2 s between gestures). Its
**windows** are ``window`` samples long, every ``hop`` samples from
``lead`` before the first spike; a window is emitted once the stream has
passed its end, if it holds at least ``min_spikes`` spikes (a press held
still is quiet for a while; such a window has nothing to classify). Every
window carries the decimated sum of the four channels (the whole pulse
current through R_ex: the film splits each pulse over the electrodes, the
sum undoes the split whatever the position), the spikes' indices and the
touches' forces inside it.

Time is the sample index, and the output is a function of the indices only,
never of how the stream was cut into blocks, nor of how the three input
streams interleave - under one assumption: a spike (or touch) of sample ``i``
arrives before a block that starts after ``i + lag``. The spike detector emits
a pulse ``refractory`` (5 ms) after its last sample, at the end of the block
that holds it (and the locator at once), so the kernel decides about index
``i`` only once a block starting beyond ``i + lag`` is in (its *frontier*
trails the start of the latest block, so any block length is fine); a lag of
0.25 s leaves a wide margin for the stages' scheduling. A spike that
arrives later than that anyway is still used (for the windows not yet
emitted) and counted as ``late``. At end of stream (:meth:`flush`) the
frontier jumps to the end.

The outputs, in index order, are :class:`Window` and :class:`EpisodeEnd`.
"""

from __future__ import annotations

import bisect
import copy
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError, InputError
from .decimate import Decimator, DecimatorState, decimation_factor

FORCES = ("placeholder", "profile")
#: |v| above this (V) is treated as 0, like the DSP stages do.
SANE_LIMIT = 1.0e6


@dataclass(frozen=True)
class EpisodeConfig:
    """Segmentation settings in seconds (the model file carries them; the stage may override gap/lag)."""

    window_s: float = 1.0
    hop_s: float = 0.5
    lead_s: float = 0.1
    gap_s: float = 1.0
    lag_s: float = 0.25
    min_spikes: int = 1
    #: a touch's force: "placeholder", the pulse sum times a fixed gain (2 N/V: it
    #: follows the pad's gain), or "profile", newtons on the force curve of the
    #: pad's profile (bioai2d.locate.force.profile_curve): the same force on any pad
    force: str = "placeholder"

    def __post_init__(self) -> None:
        if self.force not in FORCES:
            raise ConfigError(f"episodes: force must be one of {', '.join(FORCES)}, got {self.force!r}")
        for name in ("window_s", "hop_s", "gap_s", "lag_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"episodes: {name} must be a positive number of seconds, got {v!r}")
        if not (math.isfinite(self.lead_s) and 0 <= self.lead_s < self.window_s):
            raise ConfigError(f"episodes: lead_s must be in [0, window_s), got {self.lead_s!r}")
        if self.hop_s > self.window_s:
            raise ConfigError("episodes: hop_s must not exceed window_s (windows would leave holes)")
        if not (isinstance(self.min_spikes, int) and self.min_spikes >= 1):
            raise ConfigError(f"episodes: min_spikes must be a positive integer, got {self.min_spikes!r}")

    def to_dict(self) -> dict:
        return dict(vars(self))


@dataclass(frozen=True)
class Window:
    """One classifier window [start, end) of episode ``episode`` (its window number ``k``).

    ``signal``: decimated channel sum at ``rate / factor`` Hz, ``(end - start) / factor`` samples,
    sample j at index ``start + j * factor``; ``spikes``: spike indices; ``touches``:
    ``(n, 2)`` of (index, force N) - all inside the window. ``prev_last``: the last spike of
    the episode before this one (-1 if none): the pause before the episode is a timing cue
    (a press held still splits into an onset and a release episode, and the pause before the
    release is how long it was held; slaps come at a person's own pace).
    """

    episode: int
    k: int
    start: int
    end: int
    rate: float
    factor: int
    signal: np.ndarray
    spikes: np.ndarray
    touches: np.ndarray
    prev_last: int = -1


@dataclass(frozen=True)
class EpisodeEnd:
    """Episode ``episode`` closed: its last spike was at ``last``; ``windows`` were emitted."""

    episode: int
    last: int
    index: int
    windows: int


@dataclass
class EpisodeState:
    """Everything the segmenter carries between calls (deep-copy it to hand over)."""

    next_index: int | None = None
    dec: DecimatorState = field(default_factory=DecimatorState)
    buf: np.ndarray = field(default_factory=lambda: np.zeros(0))  # decimated sum
    buf_j0: int = 0  # output number of buf[0]
    spikes: list[int] = field(default_factory=list)  # sorted, not yet processed
    recent: list[int] = field(default_factory=list)  # processed, still possibly inside a window
    touches: list[tuple[int, float]] = field(default_factory=list)  # sorted by index
    frontier: int | None = None
    open_start: int | None = None  # episode's first window start (None: no open episode)
    last_spike: int = 0
    k: int = 0
    emitted: int = 0  # windows emitted in the open episode
    late: int = 0
    episodes: int = 0
    windows: int = 0
    prev_last: int = -1  # the previous episode's last spike (-1: none yet)
    # channel sums not yet decimated: [raw_index, raw_index + sum of their lengths)
    raw: list[np.ndarray] = field(default_factory=list)
    raw_index: int = 0
    raw_n: int = 0

    def copy(self) -> "EpisodeState":
        return copy.deepcopy(self)


class EpisodeSegmenter:
    """Feed ``samples(index, data)``, ``spike(index)``, ``touch(index, force)``; each returns
    the finished :class:`Window`/:class:`EpisodeEnd` items; :meth:`flush` at end of stream."""

    def __init__(self, config: EpisodeConfig, rate: float, state: EpisodeState | None = None):
        self.config = config
        self.rate = float(rate)
        self.factor = decimation_factor(self.rate)
        M = self.factor

        def samples(s: float) -> int:  # a multiple of the decimation factor, at least one
            return max(M, int(round(s * self.rate / M)) * M)

        self.window = samples(config.window_s)
        self.hop = samples(config.hop_s)
        self.lead = int(round(config.lead_s * self.rate / M)) * M
        self.gap = max(1, int(round(config.gap_s * self.rate)))
        self.dec = Decimator(self.rate, M)
        # inputs the decimator has not turned into outputs yet come on top of the lag
        self.lag = max(1, int(round(config.lag_s * self.rate))) + self.dec.half
        self.state = state if state is not None else EpisodeState()
        self.dec.state = self.state.dec

    def adopt(self, state: EpisodeState) -> None:
        self.state = state.copy()
        self.dec.state = self.state.dec

    # ------------------------------------------------------------ inputs
    def samples(self, index: int, data: np.ndarray) -> list:
        st = self.state
        x = np.asarray(data, dtype=np.float64)
        if x.ndim == 1:
            x = x[:, None]
        if x.ndim != 2:
            raise InputError(f"episodes: samples must be (n, channels), got shape {x.shape}")
        index = int(index)
        if st.next_index is not None and index < st.next_index:
            raise InputError(f"episodes: block at sample {index} before the end of the previous one ({st.next_index})")
        if x.shape[0] == 0:
            return []
        if not np.abs(x).max() <= SANE_LIMIT:  # one reduction for the common case (NaN fails it too)
            x = np.where(np.abs(x) <= SANE_LIMIT, x, 0.0)
        s = x[:, 0].copy()
        for c in range(1, x.shape[1]):  # left to right: the same sum whatever the block
            s += x[:, c]
        # The decimator runs when a window needs its signal (or once a window's worth has
        # piled up), not on every block: its per-call overhead was most of a quiet block's
        # cost, and its outputs do not depend on how its input is split (decimate.py).
        if st.raw and index != st.raw_index + st.raw_n:
            self._decimate()  # a gap: the decimator fills it with zeros
        if not st.raw:
            st.raw_index = index
        st.raw.append(s)
        st.raw_n += s.size
        if st.raw_n >= self.window:
            self._decimate()
        st.next_index = index + x.shape[0]
        # The frontier trails the *start* of this block: the spikes of this very
        # block come from the detector after it, whatever the block's length.
        out = self._advance(index - self.lag)
        self._trim()
        return out

    def spike(self, index: int) -> list:
        st = self.state
        index = int(index)
        if st.frontier is not None and index < st.frontier:
            st.late += 1
        bisect.insort(st.spikes, index)
        # a late spike is processed at once, where it still can be
        return self._advance(st.frontier) if st.frontier is not None and index < st.frontier else []

    def touch(self, index: int, force: float) -> list:
        f = float(force)
        if not math.isfinite(f):
            return []
        bisect.insort(self.state.touches, (int(index), f))
        return []

    def flush(self) -> list:
        """End of stream: every pending spike, the windows still open, the episode's end."""
        st = self.state
        if st.next_index is None:
            st.spikes.clear()
            return []
        end = max([st.next_index, *(s + 1 for s in st.spikes)])
        out = self._advance(end, final=True)
        if st.open_start is not None:
            out.extend(self._close())
        return out

    # ------------------------------------------------------------ internals
    def _decimate(self) -> None:
        """Run the pending channel sums through the decimator into the buffer."""
        st = self.state
        if not st.raw:
            return
        s = st.raw[0] if len(st.raw) == 1 else np.concatenate(st.raw)
        index = st.raw_index
        st.raw, st.raw_n = [], 0
        j0, y = self.dec.step(index, s)
        self._append(j0, y)

    def _append(self, j0: int, y: np.ndarray) -> None:
        st = self.state
        if st.buf.size == 0:
            st.buf, st.buf_j0 = y.copy(), j0
        else:
            expect = st.buf_j0 + st.buf.size
            if j0 > expect:  # should not happen (the decimator fills gaps), but stay aligned
                y = np.concatenate([np.zeros(j0 - expect), y])
            st.buf = np.concatenate([st.buf, y])

    def _trim(self) -> None:
        """Forget decimated samples that no window due after the frontier can need."""
        st = self.state
        if st.frontier is None:
            return
        first = (st.frontier - self.window - self.lead - self.hop) // self.factor - 1
        cut = min(max(0, first - st.buf_j0), st.buf.size)
        if cut:
            st.buf = st.buf[cut:].copy()
            st.buf_j0 += cut

    def _signal(self, start: int, end: int) -> np.ndarray:
        """Decimated sum for [start, end) (zeros where the buffer has nothing)."""
        self._decimate()
        st, M = self.state, self.factor
        j0, n = start // M, (end - start) // M
        out = np.zeros(n)
        a, b = max(j0, st.buf_j0), min(j0 + n, st.buf_j0 + st.buf.size)
        if b > a:
            out[a - j0:b - j0] = st.buf[a - st.buf_j0:b - st.buf_j0]
        return out

    def _window(self, ws: int, we: int) -> "Window | None":
        st = self.state
        lo, hi = bisect.bisect_left(st.recent, ws), bisect.bisect_left(st.recent, we)
        if hi - lo < self.config.min_spikes:
            return None
        t_lo = bisect.bisect_left(st.touches, (ws, -math.inf))
        t_hi = bisect.bisect_left(st.touches, (we, -math.inf))
        touches = np.array(st.touches[t_lo:t_hi], dtype=np.float64).reshape(-1, 2)
        return Window(episode=st.open_start, k=st.k, start=ws, end=we, rate=self.rate, factor=self.factor,
                      signal=self._signal(ws, we), spikes=np.array(st.recent[lo:hi], dtype=np.int64),
                      touches=touches, prev_last=st.prev_last)

    def _close(self) -> list:
        st = self.state
        end = EpisodeEnd(episode=st.open_start, last=st.last_spike, index=st.last_spike + self.gap, windows=st.emitted)
        st.open_start = None
        st.k = st.emitted = 0
        return [end]

    def _advance(self, frontier: int, final: bool = False) -> list:
        """Process every event before ``frontier``, in index order; forget what no window can need."""
        st = self.state
        out: list = []
        if st.frontier is not None and frontier < st.frontier:
            frontier = st.frontier
        while True:
            # candidate events (index, priority): a window due at `we` goes before a
            # spike at `we` (which is not inside it) and after a spike before it
            events = []
            if st.spikes and (st.spikes[0] < frontier or final):
                events.append((st.spikes[0], 1, "spike"))
            if st.open_start is not None:
                ws = st.open_start + st.k * self.hop
                we = ws + self.window
                if ws <= st.last_spike and (we <= frontier or final):
                    events.append((we, 0, "window"))
                if ws > st.last_spike:
                    # every window holding a spike is done: the episode ends after the quiet gap
                    close_at = st.last_spike + self.gap
                    if close_at <= frontier:
                        events.append((close_at, 0, "close"))
            if not events:
                break
            _, _, kind = min(events)
            if kind == "spike":
                s = st.spikes.pop(0)
                bisect.insort(st.recent, s)
                if st.open_start is None:
                    st.prev_last = st.last_spike if st.episodes else -1
                    st.open_start = ((s - self.lead) // self.factor) * self.factor
                    st.k = st.emitted = 0
                    st.episodes += 1
                st.last_spike = max(st.last_spike, s) if st.open_start is not None else s
            elif kind == "window":
                ws = st.open_start + st.k * self.hop
                w = self._window(ws, ws + self.window)
                st.k += 1
                if w is not None:
                    st.emitted += 1
                    st.windows += 1
                    out.append(w)
            else:
                out.extend(self._close())
        st.frontier = frontier
        # forget spikes and touches that no future window can contain
        if st.open_start is not None:
            horizon = st.open_start + st.k * self.hop
        else:
            horizon = frontier - self.lead - self.window
        horizon = min(horizon, frontier - self.lead - self.window)
        cut = bisect.bisect_left(st.recent, horizon)
        if cut:
            del st.recent[:cut]
        cut = bisect.bisect_left(st.touches, (horizon, -math.inf))
        if cut:
            del st.touches[:cut]
        return out
