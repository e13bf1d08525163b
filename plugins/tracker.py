"""Tracker stage: touches -> finger tracks (stable ids, speed) and swipes.

A thin adapter over :class:`bioai2d.locate.tracker.Tracker` (see there for the
Kalman filter, the gating and how a track ends). Outputs ``track`` (one
:class:`~bioai2d.messages.Track` per touch of a confirmed track, and a last
one with ``ended`` when it ends) and ``swipe`` (left/right/up/down for the
touchpad scene). Touches flagged ``poor_fit`` (not one point's split) or
``overlap`` (two fingers' pulses in one window: a position between them) are
not tracked. The output depends only on the touches' sample indices, so it is
the same for any block split; tracks still open at the end of a stream end
in :meth:`flush`.

``stack: true`` locates a held press from its pulses' summed amplitudes (the
touches carry them; see :mod:`bioai2d.locate.tracker`) with ``bayes`` on the
profile's film, or on ``calibration`` (give it the locator's calibration file:
a held press on a non-uniform film is only right with the model the locator
used). Off by default for that reason.
"""

from __future__ import annotations

import copy
from typing import Any, ClassVar

from pydantic import Field

from bioai2d.errors import InputError
from bioai2d.locate.speed import RateSpeed
from bioai2d.locate.tracker import Tracker as _Kernel, TrackerConfig, TrackerState, TrackUpdate
from bioai2d.messages import Message, Swipe, Touch, Track, new_track
from bioai2d.stage import Emitted, StageContext, StageParams, Transform


class Tracker(Transform):
    description: ClassVar[str] = "finger tracks with stable ids, speed (positions and spike rate) and swipes"
    inputs: ClassVar[dict[str, type[Message]]] = {"touch": Touch}
    outputs: ClassVar[dict[str, type[Message]]] = {"track": Track, "swipe": Swipe}

    class Params(StageParams):
        gate: float = Field(16.0, gt=0, allow_inf_nan=False, description="chi^2 gate (2 dof) to join a track")
        accel: float = Field(500.0, gt=0, allow_inf_nan=False, description="Kalman white acceleration (mm/s^2 rms)")
        gap_ms: float = Field(300.0, gt=0, le=60000, allow_inf_nan=False,
                              description="a track ends after this quiet gap (ms)")
        min_hits: int = Field(3, ge=1, le=100, description="touches before a track is confirmed and published")
        start_jump: float = Field(8.0, gt=0, allow_inf_nan=False,
                                  description="a one-touch track's second touch at most this far (mm): "
                                  "one finger's next pulse is the next hair's")
        mix_margin: float = Field(3.0, ge=0, allow_inf_nan=False,
                                  description="a touch between two fingers' tracks and farther than this from both "
                                  "(mm) is their two pulses at one instant, not tracked (0: off)")
        max_tracks: int = Field(16, ge=1, le=256, description="tracks held at once (tentative ones included)")
        swipe_distance: float = Field(30.0, gt=0, allow_inf_nan=False, description="travel that makes a swipe (mm)")
        swipe_ratio: float = Field(2.0, ge=1, allow_inf_nan=False, description="along / across travel for a swipe")
        swipe_speed: float = Field(20.0, ge=0, allow_inf_nan=False, description="minimum mean swipe speed (mm/s)")
        ignore_flags: tuple[str, ...] = Field(("poor_fit", "overlap"),
                                              description="touches with any of these flags are not tracked")
        stack: bool = Field(False, description="locate a held press from its pulses' summed amplitudes")
        calibration: str | None = Field(None, description="stack: the locator's calibration file (default: "
                                                         "the profile's film)")

    params: Params

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        p = self.params
        self._cfg = TrackerConfig(gate=p.gate, accel=p.accel, gap=p.gap_ms * 1e-3, min_hits=p.min_hits,
                                  max_tracks=p.max_tracks, swipe_distance=p.swipe_distance,
                                  swipe_ratio=p.swipe_ratio, swipe_speed=p.swipe_speed, start_jump=p.start_jump,
                                  mix_margin=p.mix_margin)
        self.kernel = _Kernel(self._cfg, RateSpeed.from_profile(ctx.profile),
                              locator=self._stack_locator(p.calibration) if p.stack else None)
        self._rate: float | None = None
        self._ignore = frozenset(p.ignore_flags)
        self.ignored = 0

    def _stack_locator(self, calibration: str | None):

        from bioai2d.locate.calibration import Calibration, calibration_file
        from bioai2d.locate.methods import TouchLocator
        from bioai2d.locate.model import model_for_film
        from bioai2d.sensor.film import film_for_profile

        model = model_for_film(film_for_profile(self.ctx.profile))
        if calibration is not None:
            path = calibration_file(self.ctx, calibration)
            cal = Calibration.load(path)
            cal.check_profile(self.ctx.profile, str(path))
            model = cal.model(model)
        return TouchLocator(model, "bayes")

    def _track(self, u: TrackUpdate, rate: float) -> tuple[str, Message]:
        # (new_track: Track(...) with every field, without the frozen __init__'s cost)
        return ("track", new_track(index=u.index, rate=rate, id=u.id, x=u.x, y=u.y, vx=u.vx, vy=u.vy, speed=u.speed,
                                   rate_speed=u.rate_speed, pulse_rate=u.rate, n=u.n, sigma=u.sigma, ended=u.ended,
                                   held=u.held))

    def process(self, port: str, msg: Message) -> Emitted:
        if not isinstance(msg, Touch):
            raise InputError(f"{self.ctx.node}: expected a Touch on {port!r}, got {type(msg).__name__}")
        self._rate = msg.rate
        flags = msg.flags
        if flags and any(f in self._ignore for f in flags):
            self.ignored += 1
            return []
        # the touch's own covariance (a locator without one: its sigma on both axes)
        if msg.sigma_x > 0 or msg.sigma_y > 0:
            cov = (msg.sigma_x ** 2, msg.cov_xy, msg.sigma_y ** 2)
        else:
            cov = (msg.sigma ** 2, 0.0, msg.sigma ** 2)
        updates, swipes = self.kernel.update(msg.index, msg.rate, msg.x, msg.y, cov, msg.amplitudes or None,
                                             msg.channel_noise or None)
        out: list[tuple[str, Message]] = [self._track(u, msg.rate) for u in updates]
        out += [("swipe", Swipe(index=s.index, rate=msg.rate, id=s.id, direction=s.direction, dx=s.dx, dy=s.dy,
                                speed=s.speed, start=s.start)) for s in swipes]
        return out

    def flush(self) -> Emitted:
        if self._rate is None:
            return []
        return [self._track(u, self._rate) for u in self.kernel.flush(self._rate)]

    def metrics(self) -> dict[str, float]:
        st = self.kernel.state
        return {"tracks_started": float(st.started), "tracks_confirmed": float(st.confirmed),
                "tracks_open": float(len(st.tracks)), "touches_ignored": float(self.ignored + st.dropped),
                "touches_between": float(st.mixed)}

    def state(self) -> Any:
        return {"rate": self._rate, "kernel": copy.deepcopy(self.kernel.state), "ignored": self.ignored}

    def restore(self, state: Any) -> None:
        if isinstance(state, dict) and isinstance(state.get("kernel"), TrackerState):
            self.kernel.state = copy.deepcopy(state["kernel"])
            self._rate = state.get("rate")
            self.ignored = int(state.get("ignored", 0))
