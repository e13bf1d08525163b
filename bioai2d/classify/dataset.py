"""Labelled windows for training and evaluation: from the simulator, or from a user's own recordings.

Both go through :func:`windows_from_signal`: the bandpass (50-600 Hz) and the
stage's own front end (:class:`~bioai2d.classify.frontend.EpisodeFrontEnd`:
spike detector, ratio locator, episode segmenter) over a whole recording, so
a model sees at training time exactly the windows the ``classifier`` stage
cuts live. A window is
labelled with the gesture span that holds all its spikes (windows across
two spans, or in a rest, are left out).

Labels file (docs/classifier.md): CSV with the header
``t_start,t_end,gesture,emotion[,participant]`` (seconds from the start of
the recording), the same table ``bioai2d simulate`` writes as
``REC.gestures.csv`` and the native format keeps as its ``gesture``
annotations. Extra columns are ignored.

The simulator's data set: synthetic participants (Supp. Fig. 25's spread
between people: bioai2d.sensor.gestures.make_participants), each performing
every one of the 24 labels for ``duration`` s, in a random order, with rests
longer than the episode gap between them. Training and held-out participants
come from different population seeds, so no held-out person was ever seen.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..atomic import replaced_atomically
from ..errors import InputError, UserError
from ..sensor.gestures import EMOTIONS, GESTURES
from .episodes import EpisodeConfig, Window

#: The spike detector settings the windows are cut with (those of configs/demo.yaml:
#: the pad's pulses are mV-sized on ~10 uV of noise). A model records them.
DETECTOR = {"threshold": 5.0, "refractory_ms": 5.0, "floor": 2.0e-5}


@dataclass
class WindowSet:
    """Windows as arrays (one row each), with labels; ``touches[toff[i]:toff[i+1]]`` are row i's."""

    signal: np.ndarray  # (N, n) float32, decimated channel sum
    spike_count: np.ndarray  # (N,)
    spikes: np.ndarray  # (S,) flat spike indices
    soff: np.ndarray  # (N + 1,)
    touches: np.ndarray  # (M, 2) flat (index, force)
    toff: np.ndarray  # (N + 1,)
    start: np.ndarray
    end: np.ndarray
    episode: np.ndarray
    k: np.ndarray
    gesture: np.ndarray  # int index into GESTURES
    emotion: np.ndarray
    group: np.ndarray  # participant number (into `participants`)
    span: np.ndarray  # labelled span number (unique over the set)
    participants: list[str]
    rate: float
    factor: int
    episodes: dict[str, Any] = field(default_factory=dict)
    prev_last: np.ndarray | None = None  # (N,) the previous episode's last spike (-1: none); see Window

    def __post_init__(self) -> None:
        if self.prev_last is None:  # a cache written before the field existed
            self.prev_last = previous_episode_ends(self)

    def __len__(self) -> int:
        return int(self.signal.shape[0])

    @property
    def joint(self) -> np.ndarray:
        return self.gesture * len(EMOTIONS) + self.emotion

    def window_spikes(self, i: int) -> np.ndarray:
        return self.spikes[self.soff[i]:self.soff[i + 1]]

    def window_touches(self, i: int) -> np.ndarray:
        return self.touches[self.toff[i]:self.toff[i + 1]]

    def save(self, path: Path) -> None:
        arrays = {k: v for k, v in vars(self).items() if isinstance(v, np.ndarray)}
        meta = {"participants": self.participants, "rate": self.rate, "factor": self.factor, "episodes": self.episodes}
        # atomically: an interrupted run must not leave a half cache that later runs trust
        with replaced_atomically(Path(path)) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, meta=json.dumps(meta), **arrays)

    @classmethod
    def load(cls, path: Path) -> "WindowSet":
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in z.files if k != "meta"}
        return cls(**arrays, **meta)

    @classmethod
    def concat(cls, parts: list["WindowSet"]) -> "WindowSet":
        parts = [p for p in parts if len(p)]
        if not parts:
            raise UserError("no labelled windows: the recordings held no gesture with spikes inside a labelled span")
        names: list[str] = []
        out: dict[str, list] = {k: [] for k in ("signal", "spike_count", "spikes", "touches", "start", "end",
                                                 "episode", "k", "gesture", "emotion", "group", "span",
                                                 "prev_last")}
        soff, toff, span0 = [0], [0], 0
        for p in parts:
            if p.rate != parts[0].rate or p.signal.shape[1] != parts[0].signal.shape[1]:
                raise UserError("recordings of different sample rates or window lengths cannot be pooled")
            remap = np.array([_index(names, n) for n in p.participants], dtype=np.int64)
            for k in out:
                v = getattr(p, k)
                if k == "group":
                    v = remap[v] if v.size else v
                elif k == "span":
                    v = v + span0
                out[k].append(v)
            soff.extend((p.soff[1:] + soff[-1]).tolist())
            toff.extend((p.toff[1:] + toff[-1]).tolist())
            span0 += int(p.span.max()) + 1 if len(p) else 0
        cat = {k: np.concatenate(v) for k, v in out.items()}
        cat["touches"] = cat["touches"].reshape(-1, 2)
        return cls(**cat, soff=np.array(soff, dtype=np.int64), toff=np.array(toff, dtype=np.int64),
                   participants=names, rate=parts[0].rate, factor=parts[0].factor, episodes=parts[0].episodes)

    def subset(self, mask: np.ndarray) -> "WindowSet":
        idx = np.flatnonzero(mask)
        sp = [self.window_spikes(i) for i in idx]
        to = [self.window_touches(i) for i in idx]
        return WindowSet(
            signal=self.signal[idx], spike_count=self.spike_count[idx],
            spikes=np.concatenate(sp) if sp else np.zeros(0, np.int64),
            soff=np.concatenate([[0], np.cumsum([len(s) for s in sp])]).astype(np.int64),
            touches=(np.concatenate(to) if to else np.zeros((0, 2))).reshape(-1, 2),
            toff=np.concatenate([[0], np.cumsum([len(t) for t in to])]).astype(np.int64),
            start=self.start[idx], end=self.end[idx], episode=self.episode[idx], k=self.k[idx],
            gesture=self.gesture[idx], emotion=self.emotion[idx], group=self.group[idx], span=self.span[idx],
            prev_last=self.prev_last[idx], participants=self.participants, rate=self.rate, factor=self.factor, episodes=self.episodes)


def previous_episode_ends(ws: "WindowSet") -> np.ndarray:
    """Each window's ``prev_last`` (the last spike of the participant's episode before its own,
    -1 for the first) from the windows' own spikes: what the segmenter gives, as long as every
    spike of the recording is in some window of the set (true of the simulator's sessions,
    whose rests hold no spikes)."""
    out = np.full(len(ws), -1, np.int64)
    for g in np.unique(ws.group):
        idx = np.flatnonzero(ws.group == g)
        last: dict[int, int] = {}
        for i in idx:
            sp = ws.window_spikes(i)
            if sp.size:
                last[int(ws.episode[i])] = max(last.get(int(ws.episode[i]), -1), int(sp.max()))
        eps = sorted(last)
        prev = {e: (last[eps[j - 1]] if j else -1) for j, e in enumerate(eps)}
        out[idx] = [prev.get(int(ws.episode[i]), -1) for i in idx]
    return out


def _index(names: list[str], n: str) -> int:
    if n not in names:
        names.append(n)
    return names.index(n)


# ------------------------------------------------------------------ windows


def windows(samples: np.ndarray, rate: float, config: EpisodeConfig, detector: dict | None = None,
            profile=None) -> list[Window]:
    """Bandpass a whole recording and cut its windows with the stage's own front end."""
    from ..dsp.bandpass import BandpassFilter
    from ..dsp.ratio import RatioMap
    from ..sensor.film import film_for_profile
    from ..sensor.profile import default_profile
    from .frontend import EpisodeFrontEnd

    filtered = BandpassFilter(rate, 50.0, 600.0, 4).process(samples)
    fe = EpisodeFrontEnd(rate, config, detector or DETECTOR, RatioMap.from_film(film_for_profile(profile or default_profile())),
                         channels=samples.shape[1])
    items = fe.step(0, filtered) + fe.flush()
    return [w for w in items if isinstance(w, Window)]


def windows_from_signal(samples: np.ndarray, rate: float, labels: list[dict[str, Any]], config: EpisodeConfig,
                        participant_default: str = "user", detector: dict | None = None, profile=None,
                        source: str = "") -> WindowSet:
    """Labelled windows of one recording; ``labels``: rows with t_start, t_end, gesture, emotion[, participant]."""
    wins = windows(samples, rate, config, detector, profile)
    spans = []
    for j, row in enumerate(labels):
        g, e = str(row["gesture"]), str(row["emotion"])
        if g not in GESTURES or e not in EMOTIONS:
            raise InputError.at(source, j + 2, f"unknown label {g}/{e}: gestures are {', '.join(GESTURES)}; "
                                               f"emotions {', '.join(EMOTIONS)}")
        spans.append((int(math.floor(float(row["t_start"]) * rate)), int(math.ceil(float(row["t_end"]) * rate)),
                      GESTURES.index(g), EMOTIONS.index(e), str(row.get("participant") or participant_default)))
    starts = np.array([s[0] for s in spans], dtype=np.int64)
    keep: list[tuple[Window, int]] = []
    for w in wins:
        j = int(np.searchsorted(starts, w.spikes[0], side="right")) - 1
        if j >= 0 and spans[j][0] <= w.spikes[0] and w.spikes[-1] < spans[j][1]:
            keep.append((w, j))
    names: list[str] = []
    n = wins[0].signal.size if wins else int(round(config.window_s * rate)) // 5
    sp = [w.spikes for w, _ in keep]
    to = [w.touches for w, _ in keep]
    factor = wins[0].factor if wins else 1
    return WindowSet(
        signal=np.array([w.signal for w, _ in keep], dtype=np.float32).reshape(len(keep), n),
        spike_count=np.array([len(s) for s in sp], dtype=np.int64),
        spikes=np.concatenate(sp) if sp else np.zeros(0, np.int64),
        soff=np.concatenate([[0], np.cumsum([len(s) for s in sp])]).astype(np.int64),
        touches=(np.concatenate(to) if to else np.zeros((0, 2))).reshape(-1, 2),
        toff=np.concatenate([[0], np.cumsum([len(t) for t in to])]).astype(np.int64),
        start=np.array([w.start for w, _ in keep], dtype=np.int64),
        end=np.array([w.end for w, _ in keep], dtype=np.int64),
        episode=np.array([w.episode for w, _ in keep], dtype=np.int64),
        k=np.array([w.k for w, _ in keep], dtype=np.int64),
        gesture=np.array([spans[j][2] for _, j in keep], dtype=np.int64),
        emotion=np.array([spans[j][3] for _, j in keep], dtype=np.int64),
        group=np.array([_index(names, spans[j][4]) for _, j in keep], dtype=np.int64),
        span=np.array([j for _, j in keep], dtype=np.int64),
        prev_last=np.array([w.prev_last for w, _ in keep], dtype=np.int64),
        participants=names, rate=float(rate), factor=int(factor), episodes=config.to_dict())


# ---------------------------------------------------------------- simulator


@dataclass(frozen=True)
class SimSpec:
    """Synthetic participants ``population``/1..``count``, each doing all 24 labels once."""

    population: int = 1
    count: int = 8
    duration: float = 10.0
    rest: float = 2.5
    spread: tuple[tuple[str, float], ...] = (("speed", 0.2), ("force", 0.2), ("rhythm", 0.12), ("irregularity", 0.25))


def participant_scenario(spec: SimSpec, k: int):
    """The scenario of participant k (1-based) of ``spec``: the 24 labels in a random order."""
    from ..sensor.scenario import scenario_from_data

    rng = np.random.default_rng([spec.population, k, 0x5E7])
    labels = [(g, e) for g in GESTURES for e in EMOTIONS]
    order = rng.permutation(len(labels))
    session: list[dict[str, Any]] = [{"rest": 1.0}]
    for j in order:
        g, e = labels[j]
        session.append({"gesture": g, "emotion": e, "duration": spec.duration, "participant": k})
        session.append({"rest": spec.rest})
    data = {"version": 1, "name": f"pop{spec.population}-p{k}", "seed": int(spec.population * 1000 + k),
            "participants": {"count": spec.count, "seed": spec.population, "spread": dict(spec.spread)},
            "session": session}

    class _Lines:
        def line(self, loc):
            return 0

    return scenario_from_data(data, file="<dataset>", lines=_Lines())


def _simulate_one(args) -> WindowSet:
    spec, k, config = args
    from ..sensor.profile import default_profile
    from ..sensor.simulator import simulate

    sc = participant_scenario(spec, k)
    res = simulate(default_profile(), sc)
    name = f"pop{spec.population}/{res.gestures[0]['participant']}" if res.gestures else f"pop{spec.population}/{k}"
    rows = [dict(g, participant=name) for g in res.gesture_rows()]
    return windows_from_signal(res.samples, res.rate, rows, config, source=sc.name)


def _cache_path(cache: Path, spec: SimSpec, config: EpisodeConfig) -> Path:
    key = hashlib.sha1(json.dumps([vars(spec), config.to_dict(), DETECTOR, 2], sort_keys=True, default=list)
                       .encode()).hexdigest()[:12]
    return cache / f"sim-pop{spec.population}-{spec.count}x{spec.duration:g}-{key}.npz"


def _cached_prefix(cache: Path, spec: SimSpec, config: EpisodeConfig) -> tuple[int, WindowSet | None]:
    """The largest cached population ``spec.population``/1..m with m < ``spec.count`` and otherwise
    the same spec: participant k depends only on (population, k), never on the count, so growing a
    training population simulates only the new people."""
    best = 0
    for f in cache.glob(f"sim-pop{spec.population}-*x{spec.duration:g}-*.npz"):
        try:
            m = int(f.name.split("-")[2].split("x")[0])
        except ValueError:
            continue
        if best < m < spec.count and f == _cache_path(cache, replace(spec, count=m), config):
            best = m
    if not best:
        return 0, None
    return best, WindowSet.load(_cache_path(cache, replace(spec, count=best), config))


def simulated(spec: SimSpec, config: EpisodeConfig, cache: Path | None = None, workers: int = 2,
              log=lambda *a: None) -> WindowSet:
    """All participants of ``spec`` (cached as npz under ``cache``, keyed by the spec and the config)."""
    path = _cache_path(cache, spec, config) if cache else None
    if path is not None and path.exists():
        return WindowSet.load(path)
    done, head = _cached_prefix(cache, spec, config) if cache else (0, None)
    parts: list[WindowSet] = [head] if head is not None else []
    if done:
        log(f"  participants 1..{done} of population {spec.population} from the cache")
    jobs = [(spec, k, config) for k in range(done + 1, spec.count + 1)]
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            for k, p in enumerate(ex.map(_simulate_one, jobs), done + 1):
                log(f"  simulated participant {k}/{spec.count} of population {spec.population}: {len(p)} windows")
                parts.append(p)
    else:
        for k, job in enumerate(jobs, done + 1):
            parts.append(_simulate_one(job))
            log(f"  simulated participant {k}/{spec.count} of population {spec.population}: {len(parts[-1])} windows")
    ws = WindowSet.concat(parts)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        ws.save(path)
    return ws


# ---------------------------------------------------------------- recordings


def read_labels(path: Path) -> list[dict[str, Any]]:
    """A labels CSV: header t_start,t_end,gesture,emotion[,participant]; '#' lines are comments.

    Times are on the recording's own time axis (the CSV's ``t`` column), in seconds."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError.at(path, 0, f"cannot read labels: {exc.strerror or exc}") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError.at(path, 0, "empty labels file (need a header t_start,t_end,gesture,emotion)")
    rows = list(csv.DictReader(lines))
    need = {"t_start", "t_end", "gesture", "emotion"}
    missing = need - set(rows[0].keys() if rows else csv.reader([lines[0]]).__next__())
    if missing:
        raise InputError.at(path, 1, f"labels header lacks {', '.join(sorted(missing))} "
                                     f"(need t_start,t_end,gesture,emotion[,participant])")
    out = []
    for j, r in enumerate(rows, 2):
        try:
            t0, t1 = float(r["t_start"]), float(r["t_end"])
        except (TypeError, ValueError):
            raise InputError.at(path, j, "t_start and t_end must be numbers (seconds)") from None
        if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0 >= 0):
            raise InputError.at(path, j, f"need 0 <= t_start < t_end, got {t0}, {t1}")
        out.append({"t_start": t0, "t_end": t1, "gesture": (r["gesture"] or "").strip(),
                    "emotion": (r["emotion"] or "").strip(), "participant": (r.get("participant") or "").strip()})
    out.sort(key=lambda r: r["t_start"])
    return out


def labels_for(recording: Path, labels: Path | None) -> tuple[list[dict[str, Any]], str]:
    """The labels of a recording: the given file, else its ``REC.gestures.csv`` sidecar, else
    (native recordings) its gesture annotations."""
    if labels is not None:
        return read_labels(labels), str(labels)
    side = recording.with_name(recording.stem + ".gestures.csv")
    if side.exists():
        return read_labels(side), str(side)
    if recording.suffix.lower() == ".mcap":
        from ..recording import open_recording

        rec = open_recording(recording)
        try:
            rows = rec.gestures
        finally:
            rec.close()
        if rows:
            return sorted(rows, key=lambda r: float(r["t_start"])), str(recording)
    raise InputError.at(recording, 0, "no labels: give --labels FILE (CSV t_start,t_end,gesture,emotion[,participant]) "
                                      "or put REC.gestures.csv beside the recording")


def from_recordings(pairs: Iterable[tuple[Path, Path | None]], config: EpisodeConfig) -> WindowSet:
    from ..recording import read_recording

    parts = []
    for rec_path, lab_path in pairs:
        rec = read_recording(rec_path)
        rows, src = labels_for(Path(rec_path), lab_path)
        t0 = float(getattr(rec, "t0", 0.0) or 0.0)
        rows = [dict(r, t_start=float(r["t_start"]) - t0, t_end=float(r["t_end"]) - t0) for r in rows]
        parts.append(windows_from_signal(np.asarray(rec.data, dtype=np.float64), float(rec.rate), rows, config,
                                         participant_default=Path(rec_path).stem, source=src))
    return WindowSet.concat(parts)
