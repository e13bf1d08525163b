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
    recording: np.ndarray | None = None  # (N,) recording number (into `recordings`): hold-out by file stem
    recordings: list[str] | None = None

    def __post_init__(self) -> None:
        if self.prev_last is None:  # a cache written before the field existed
            self.prev_last = previous_episode_ends(self)
        if self.recording is None:  # a cache written before the field existed: one session per person
            self.recording, self.recordings = self.group.copy(), list(self.participants)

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
        meta = {"participants": self.participants, "recordings": self.recordings, "rate": self.rate,
                "factor": self.factor, "episodes": self.episodes}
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
        recs: list[str] = []
        out: dict[str, list] = {k: [] for k in ("signal", "spike_count", "spikes", "touches", "start", "end",
                                                 "episode", "k", "gesture", "emotion", "group", "span",
                                                 "prev_last", "recording")}
        soff, toff, span0 = [0], [0], 0
        for p in parts:
            if p.rate != parts[0].rate or p.signal.shape[1] != parts[0].signal.shape[1]:
                raise UserError("recordings of different sample rates or window lengths cannot be pooled")
            remap = {"group": np.array([_index(names, n) for n in p.participants], dtype=np.int64),
                     "recording": np.array([_index(recs, n) for n in p.recordings], dtype=np.int64)}
            for k in out:
                v = getattr(p, k)
                if k in remap:
                    v = remap[k][v] if v.size else v
                elif k == "span":
                    v = v + span0
                out[k].append(v)
            soff.extend((p.soff[1:] + soff[-1]).tolist())
            toff.extend((p.toff[1:] + toff[-1]).tolist())
            span0 += int(p.span.max()) + 1 if len(p) else 0
        cat = {k: np.concatenate(v) for k, v in out.items()}
        cat["touches"] = cat["touches"].reshape(-1, 2)
        return cls(**cat, soff=np.array(soff, dtype=np.int64), toff=np.array(toff, dtype=np.int64),
                   participants=names, recordings=recs, rate=parts[0].rate, factor=parts[0].factor,
                   episodes=parts[0].episodes)

    def subset(self, mask: np.ndarray) -> "WindowSet":
        """The windows of ``mask``, naming only the participants and recordings they hold (so
        ``len(sub.participants)`` is the number of people in the subset, not in the whole set)."""
        idx = np.flatnonzero(mask)
        sp = [self.window_spikes(i) for i in idx]
        to = [self.window_touches(i) for i in idx]
        group, participants = _compact(self.group[idx], self.participants)
        recording, recordings = _compact(self.recording[idx], self.recordings)
        return WindowSet(
            signal=self.signal[idx], spike_count=self.spike_count[idx],
            spikes=np.concatenate(sp) if sp else np.zeros(0, np.int64),
            soff=np.concatenate([[0], np.cumsum([len(s) for s in sp])]).astype(np.int64),
            touches=(np.concatenate(to) if to else np.zeros((0, 2))).reshape(-1, 2),
            toff=np.concatenate([[0], np.cumsum([len(t) for t in to])]).astype(np.int64),
            start=self.start[idx], end=self.end[idx], episode=self.episode[idx], k=self.k[idx],
            gesture=self.gesture[idx], emotion=self.emotion[idx], group=group, span=self.span[idx],
            prev_last=self.prev_last[idx], participants=participants, rate=self.rate, factor=self.factor,
            episodes=self.episodes, recording=recording, recordings=recordings)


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


def _compact(index: np.ndarray, names: list[str]) -> tuple[np.ndarray, list[str]]:
    """``index`` renumbered over the names it uses (in their original order), and those names."""
    used = np.unique(index)
    remap = np.zeros(len(names), np.int64)
    remap[used] = np.arange(len(used))
    return remap[index], [names[i] for i in used]


def _index(names: list[str], n: str) -> int:
    if n not in names:
        names.append(n)
    return names.index(n)


# ------------------------------------------------------------------ windows


def windows(samples: np.ndarray, rate: float, config: EpisodeConfig, detector: dict | None = None,
            profile=None, gaps: Iterable[tuple[int, int]] = ()) -> list[Window]:
    """Bandpass a whole recording and cut its windows with the stage's own front end.

    ``gaps``: ``(row, missing)`` (a native recording's :attr:`~bioai2d.recording.NativeRecording.gaps`).
    The front end gets each gap-free stretch at its stream index, as a replay plays it to the live
    stage, so a window's indices are on the recording's time axis (``index / rate`` s from row 0) and
    the missing samples are missing (the segmenter fills them with zeros), not the next ones moved up.
    The bandpass bridges a gap, as the ``bandpass`` stage does."""
    from ..dsp.bandpass import BandpassFilter
    from ..dsp.ratio import RatioMap
    from ..recording import stretches
    from ..sensor.film import film_for_profile
    from ..sensor.profile import default_profile
    from .frontend import EpisodeFrontEnd

    filtered = BandpassFilter(rate, 50.0, 600.0, 4).process(samples)
    pad = profile or default_profile()
    fe = EpisodeFrontEnd(rate, config, detector or DETECTOR, RatioMap.from_film(film_for_profile(pad)),
                         channels=samples.shape[1], force_curve=_force_curve(pad) if config.force == "profile" else None)
    items: list = []
    for index, start, stop, _missing in stretches(filtered.shape[0], gaps):
        items += fe.step(index, filtered[start:stop])
    items += fe.flush()
    return [w for w in items if isinstance(w, Window)]


def _force_curve(profile):
    from ..locate.force import profile_curve

    return profile_curve(profile)


def windows_from_signal(samples: np.ndarray, rate: float, labels: list[dict[str, Any]], config: EpisodeConfig,
                        participant_default: str = "user", detector: dict | None = None, profile=None,
                        source: str = "", recording: str = "", gaps: Iterable[tuple[int, int]] = ()) -> WindowSet:
    """Labelled windows of one recording; ``labels``: rows with t_start, t_end, gesture, emotion[, participant]
    (a user's rows are checked first by :func:`check_spans`), times in s from row 0 on the recording's
    time axis, which runs on over its ``gaps`` (see :func:`windows`): a label's span is compared with
    the windows' stream indices, never with rows; ``recording``: its name (default: the participant
    default, e.g. the file stem)."""
    wins = windows(samples, rate, config, detector, profile, gaps)
    spans = []
    for row in labels:
        g, e = str(row["gesture"]), str(row["emotion"])
        if g not in GESTURES or e not in EMOTIONS:
            raise InputError.at(source, int(row.get("line", 0)), f"unknown label {g}/{e}")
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
        participants=names, rate=float(rate), factor=int(factor), episodes=config.to_dict(),
        recording=np.zeros(len(keep), np.int64), recordings=[recording or participant_default])


# ---------------------------------------------------------------- simulator


@dataclass(frozen=True)
class SimSpec:
    """Synthetic participants ``population``/1..``count``, each doing all 24 labels once:
    on the default pad, or (``pads``) each on a pad of their own, pad k of
    ``population`` (:func:`bioai2d.sensor.pads.draw_pad`): a population of
    pads as well as of people, never one of another population's."""

    population: int = 1
    count: int = 8
    duration: float = 10.0
    rest: float = 2.5
    spread: tuple[tuple[str, float], ...] = (("speed", 0.2), ("force", 0.2), ("rhythm", 0.12), ("irregularity", 0.25))
    pads: bool = False
    pad: tuple[int, int] | None = None  # everyone on this one pad (population, k) instead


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
    drawn = spec.pad is not None or spec.pads
    if drawn:
        from ..sensor.pads import draw_pad

        profile, artefacts = draw_pad(*spec.pad) if spec.pad is not None else draw_pad(spec.population, k)
    else:
        profile, artefacts = default_profile(), None
    res = simulate(profile, sc, artefacts=artefacts)
    name = f"pop{spec.population}/{res.gestures[0]['participant']}" if res.gestures else f"pop{spec.population}/{k}"
    rows = [dict(g, participant=name) for g in res.gesture_rows()]
    # the front end's locator knows the pad (as a user's scene names its profile)
    return windows_from_signal(res.samples, res.rate, rows, config, source=sc.name, recording=name,
                               profile=profile if drawn else None)


def _cache_path(cache: Path, spec: SimSpec, config: EpisodeConfig) -> Path:
    # (the keys of caches from before pads: a field at its default is left out)
    sv = {k: v for k, v in vars(spec).items() if k not in ("pads", "pad") or v}
    if spec.pads or spec.pad is not None:
        from ..sensor.pads import PADS_VERSION

        sv["pads"] = PADS_VERSION  # a change to how pads are drawn is a new data set
    ep = {k: v for k, v in config.to_dict().items() if k != "force" or v != "placeholder"}  # (keys from before it)
    key = hashlib.sha1(json.dumps([sv, ep, DETECTOR, 2], sort_keys=True, default=list)
                       .encode()).hexdigest()[:12]
    return cache / f"sim-pop{spec.population}{_pad_tag(spec)}-{spec.count}x{spec.duration:g}-{key}.npz"


def _pad_tag(spec: SimSpec) -> str:
    return f"pad{spec.pad[0]}_{spec.pad[1]}" if spec.pad is not None else ("pads" if spec.pads else "")


def _cached_prefix(cache: Path, spec: SimSpec, config: EpisodeConfig) -> tuple[int, WindowSet | None]:
    """The largest cached population ``spec.population``/1..m with m < ``spec.count`` and otherwise
    the same spec: participant k depends only on (population, k), never on the count, so growing a
    training population simulates only the new people."""
    best = 0
    for f in cache.glob(f"sim-pop{spec.population}{_pad_tag(spec)}-*x{spec.duration:g}-*.npz"):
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

#: A labels file's columns; ``participant`` is optional (default: the recording's file stem).
LABEL_COLUMNS = ("t_start", "t_end", "gesture", "emotion")
LABELS_HEADER = "t_start,t_end,gesture,emotion[,participant]"
#: The sidecars a recording's labels may sit in, tried in this order (``REC.labels.csv`` is also
#: the CSV interchange's sidecar name: bioai2d.recording.interchange reads one in this format as gestures).
LABEL_SIDECARS = (".gestures.csv", ".labels.csv")


def read_labels(path: Path) -> list[dict[str, Any]]:
    """A labels CSV: header t_start,t_end,gesture,emotion[,participant]; '#' lines are comments.

    Times are on the recording's own time axis (the CSV's ``t`` column), in seconds. Each row keeps
    its ``line`` in the file; :func:`check_spans` validates them all (file, line and column named)."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError.at(path, 0, f"cannot read labels: {getattr(exc, 'strerror', None) or exc}") from None
    numbered = [(no, ln) for no, ln in enumerate(text.splitlines(), 1)
                if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        raise InputError.at(path, 0, f"empty labels file (need a header {LABELS_HEADER})")
    head_no, head = numbered[0]
    columns = [c.strip().strip('"') for c in next(csv.reader([head]))]
    missing = [c for c in LABEL_COLUMNS if c not in columns]
    if missing:
        raise InputError.at(path, head_no, f"labels header lacks {', '.join(missing)} (need {LABELS_HEADER})")
    out = []
    for no, ln in numbered[1:]:
        cells = next(csv.reader([ln]))
        if len(cells) < len(columns):
            raise InputError.at(path, no, f"row has {len(cells)} field(s), the header {len(columns)}")
        r = {c: v.strip() for c, v in zip(columns, cells)}
        for name in ("t_start", "t_end"):
            try:
                r[name] = float(r[name])
            except ValueError:
                raise InputError.at(path, no, f"{name} {r[name]!r} is not a number (seconds)") from None
        out.append({"t_start": r["t_start"], "t_end": r["t_end"], "gesture": r["gesture"], "emotion": r["emotion"],
                    "participant": r.get("participant", ""), "line": no})
    return check_spans(out, path)


def _at(source: Path | str, row: dict[str, Any], message: str) -> InputError:
    """An error at a labels row: its file line, or (a native recording's annotations) its number."""
    if row.get("line"):
        return InputError.at(source, int(row["line"]), message)
    return InputError.at(source, 0, f"gesture annotation {row.get('n', '?')}: {message}")


def check_spans(rows: list[dict[str, Any]], source: Path | str, duration: float | None = None,
                gap_s: float | None = None) -> list[dict[str, Any]]:
    """The rows sorted by time, or the first problem as an InputError naming the file, line and column:
    an unknown gesture or emotion, a reversed, empty or negative span, a span past the recording's
    end (``duration``: s from its start on its time axis, any gaps included), spans that overlap, a
    participant left blank among named rows, or two people's spans closer than ``gap_s`` (one touch
    episode would hold both)."""
    for r in rows:
        t0, t1 = r["t_start"], r["t_end"]
        if not (math.isfinite(t0) and math.isfinite(t1)):
            raise _at(source, r, f"t_start and t_end must be finite, got {t0}, {t1}")
        if t0 < 0:
            raise _at(source, r, f"t_start {t0:g} is before the recording starts (need 0 <= t_start < t_end)")
        if t1 <= t0:
            raise _at(source, r, f"t_end {t1:g} is not after t_start {t0:g} (need 0 <= t_start < t_end)")
        if duration is not None and t1 > duration:
            raise _at(source, r, f"t_end {t1:g} is past the recording's end ({duration:g} s)")
        if r["gesture"] not in GESTURES:
            raise _at(source, r, f"gesture {r['gesture']!r} is not one of {', '.join(GESTURES)}")
        if r["emotion"] not in EMOTIONS:
            raise _at(source, r, f"emotion {r['emotion']!r} is not one of {', '.join(EMOTIONS)}")
    named = [r for r in rows if r.get("participant")]
    if named and len(named) < len(rows):
        blank = next(r for r in rows if not r.get("participant"))
        raise _at(source, blank, f"participant is blank, but other rows name one ({named[0]['participant']!r}): "
                                 f"fill it in, or leave the column blank throughout (the file stem)")
    out = sorted(rows, key=lambda r: (r["t_start"], r["t_end"]))
    for a, b in zip(out, out[1:]):
        if b["t_start"] < a["t_end"]:
            where = f"line {a['line']}" if a.get("line") else f"annotation {a.get('n', '?')}"
            raise _at(source, b, f"t_start {b['t_start']:g} overlaps the span of {where} "
                                 f"({a['t_start']:g}-{a['t_end']:g} s): spans must not overlap")
        if gap_s is not None and a.get("participant") != b.get("participant") and b["t_start"] - a["t_end"] < gap_s:
            raise _at(source, b, f"participant changes from {a.get('participant')!r} to {b.get('participant')!r} "
                                 f"{b['t_start'] - a['t_end']:g} s after the previous span: leave at least the "
                                 f"episode gap ({gap_s:g} s), else one touch episode would hold both people")
    return out


def _annotation_rows(recording: Path) -> list[dict[str, Any]]:
    """A native recording's gesture annotations as label rows (numbered, for error messages)."""
    from ..recording import open_recording

    rec = open_recording(recording)
    try:
        rows = rec.gestures
    finally:
        rec.close()
    return [{"t_start": float(r["t_start"]), "t_end": float(r["t_end"]), "gesture": str(r.get("gesture", "")),
             "emotion": str(r.get("emotion", "")), "participant": str(r.get("participant") or ""), "n": k}
            for k, r in enumerate(rows, 1)]


def labels_for(recording: Path, labels: Path | None) -> tuple[list[dict[str, Any]], str]:
    """The labels of a recording: the given file, else its ``REC.gestures.csv`` sidecar, else a
    ``REC.labels.csv`` in the labels format, else (native recordings) its gesture annotations."""
    if labels is not None:
        return read_labels(labels), str(labels)
    from ..recording.interchange import CSV_SIDECARS, sidecar_kind

    for suffix in LABEL_SIDECARS:
        side = recording.with_name(recording.stem + suffix)
        if side.exists() and sidecar_kind(side, CSV_SIDECARS[suffix]) == "gesture":
            return read_labels(side), str(side)
    if recording.suffix.lower() == ".mcap" and recording.exists():
        rows = _annotation_rows(recording)
        if rows:
            return check_spans(rows, recording), str(recording)
    raise InputError.at(recording, 0, f"no labels for this recording: give --labels FILE after its --recording "
                                      f"(CSV {LABELS_HEADER}) or put REC.gestures.csv beside it")


def recording_windows(rec_path: Path, lab_path: Path | None, config: EpisodeConfig) -> WindowSet:
    """One labelled recording's windows, its labels checked against it first (nothing is cut from a
    recording whose labels are wrong)."""
    from ..recording import read_recording, stretches

    rec_path = Path(rec_path)
    rows, src = labels_for(rec_path, lab_path)
    rec = read_recording(rec_path)
    t0 = float(getattr(rec, "t0", 0.0) or 0.0)
    rate = float(rec.rate)
    n = int(np.asarray(rec.data).shape[0])
    # samples a serial link lost (or damage cost): the time axis runs on over them, the rows do not
    gaps = [(int(r), int(m)) for r, m in getattr(rec, "gaps", ()) or ()]
    parts = stretches(n, gaps)
    end = parts[-1][0] + parts[-1][2] - parts[-1][1] if parts else 0  # stream index past the last row
    # labels are on the recording's own time axis (t0 + index / rate); one sample of slack for a
    # t_end written as its last t + step
    rows = [dict(r, t_start=r["t_start"] - t0, t_end=r["t_end"] - t0) for r in rows]
    rows = check_spans(rows, src, duration=end / rate + 1.0 / rate, gap_s=config.gap_s)
    return windows_from_signal(np.asarray(rec.data, dtype=np.float64), rate, rows, config,
                               participant_default=rec_path.stem, source=src, recording=rec_path.stem, gaps=gaps)


def from_recordings(pairs: Iterable[tuple[Path, Path | None]], config: EpisodeConfig) -> WindowSet:
    """(recording, labels or None) pairs -> one WindowSet (participant: the labels' column, else the stem)."""
    pairs = list(pairs)
    stems = [Path(r).stem for r, _ in pairs]
    dup = next((s for s in stems if stems.count(s) > 1), None)
    if dup is not None:
        # the stem names a recording (for --holdout and the default participant): two of them would merge
        raise UserError(f"two recordings share the file stem {dup!r}: rename one")
    return WindowSet.concat([recording_windows(Path(r), lab, config) for r, lab in pairs])
