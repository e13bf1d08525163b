"""Samples -> spikes -> touches -> episode windows, as one pure kernel (what the stage and the data sets run).

The classifier cuts its episodes from a spike and touch stream of its own,
made from the bandpassed samples by the same kernels as the ``spike_detector``
and ``locator`` stages (:class:`bioai2d.dsp.spikes.SpikeDetector`,
:func:`bioai2d.dsp.ratio.locate_one`), rather than from those stages' outputs
through the graph. Two reasons:

* **Determinism.** The graph delivers a block's spikes some time after the
  block itself, through another stage's queue; how long after depends on
  scheduling, so a kernel fed by both edges must guess a bound (it was tried:
  at 0.3 s blocks, spikes arrived after their windows had been decided).
  Derived from the one ordered sample stream, the windows are a function of
  the sample indices alone, for any block size and any scheduling, as
  DESIGN.md asks of every event.
* **The model's own settings.** A model was trained on windows cut with
  particular detector settings (its metadata's ``detector``); the scene's
  ``spikes`` node may run others (the stock scenes differ in ``floor``), and
  the classifier should see the episodes it was trained on.

The cost is a second spike detector over the same samples. It is a cheaper
one than the graph's: the episodes need each spike's index, its peak
amplitudes and the noise (for the touch's force), never the matched-filter
fit, so it runs with ``fit=False``, which skips the fit and the noise correlations it
needs (those were ~70 % of the stage's cost on a touched pad). What it emits
is otherwise the same: the fit takes no part in finding, grouping or
accepting a pulse (tests/test_classify_kernels.py compares it with the full
detector).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from ..dsp.ratio import RatioMap, locate_one
from ..errors import ConfigError
from ..dsp.spikes import DetectorConfig, DetectorState, SpikeDetector
from .episodes import EpisodeConfig, EpisodeSegmenter, EpisodeState

#: The locator's placeholder force gain (N per V of the amplitude sum), as plugins/locator.py.
FORCE_PER_VOLT = 2.0


@dataclass
class FrontEndState:
    detector: DetectorState
    episodes: EpisodeState

    def copy(self) -> "FrontEndState":
        return copy.deepcopy(self)


class EpisodeFrontEnd:
    """``step(index, filtered_block)`` -> Window / EpisodeEnd items; ``flush()`` at end of stream."""

    def __init__(self, rate: float, episodes: EpisodeConfig, detector: dict, ratio_map: RatioMap,
                 channels: int = 4, force_curve=None):
        """``force_curve``: the pad's (a :class:`~bioai2d.locate.force.ForceCurve`), needed when
        ``episodes.force`` is "profile"."""
        if episodes.force == "profile" and force_curve is None:
            raise ConfigError("classifier front end: episodes.force 'profile' needs the pad's force curve")
        self.force = force_curve.one if episodes.force == "profile" else None
        self.rate = float(rate)
        self.detector = SpikeDetector(DetectorConfig.from_ms(self.rate, **detector), channels=channels, fit=False)
        self.segmenter = EpisodeSegmenter(episodes, self.rate)
        self.map = ratio_map
        self.spikes = 0
        self.touches = 0

    @property
    def state(self) -> FrontEndState:
        return FrontEndState(self.detector.state, self.segmenter.state)

    def adopt(self, state: FrontEndState) -> None:
        self.detector.adopt(state.detector)
        self.segmenter.adopt(state.episodes)

    def _feed(self, events) -> list:
        out: list = []
        for e in events:
            out += self.segmenter.spike(e.index)
            self.spikes += 1
            # noise of one channel: the spike carries the sum's (independent, equal channels)
            loc = locate_one(e.amplitudes, e.noise / 2.0, self.map, FORCE_PER_VOLT)
            if loc.ok:
                force = loc.force if self.force is None else self.force(loc.force / FORCE_PER_VOLT)
                out += self.segmenter.touch(e.index, force)
                self.touches += 1
        return out

    def step(self, index: int, block: np.ndarray) -> list:
        # the block's spikes first: they are never later than the frontier (it trails the block's start)
        out = self._feed(self.detector.step(index, block))
        out += self.segmenter.samples(index, block)
        return out

    def flush(self) -> list:
        out = self._feed(self.detector.flush())
        return out + self.segmenter.flush()
