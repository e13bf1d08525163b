"""The triboelectric pulse (Supp. Note 1, eq. 11-17) and its magnitudes against Supp. Table 2."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import trapezoid

from bioai2d.config import YamlLines
from bioai2d.sensor.artefacts import Artefacts
from bioai2d.sensor.profile import default_profile
from bioai2d.sensor.scenario import scenario_from_data
from bioai2d.sensor.simulator import Simulation
from bioai2d.sensor.tribo import EPS0, HairEvents, Tribo

# Supp. Table 2, as printed
TABLE2 = dict(eps_r=3.0, d1=100e-6, sigma=8e-6, area=10e-6, c_d=200e-12, c_e=10e-12)


def test_the_profile_carries_table_2():
    tr = Tribo.from_profile(default_profile())
    for k, v in TABLE2.items():
        assert getattr(tr, k) == pytest.approx(v, rel=1e-12), k


def test_q_sc_follows_eq_11_to_16():
    tr = Tribo.from_profile(default_profile())
    # no coupling: all of sigma S (eq. 11 with C_H = 0)
    assert tr.q_sc(0.0) == pytest.approx(TABLE2["sigma"] * TABLE2["area"])
    # approaching (eq. 13-14): the closer, the more C_Air, the less Q_SC
    d = np.geomspace(10e-3, 0.1e-3, 50)
    assert np.all(np.diff(tr.q_sc(tr.c_air(d))) < 0)
    # contact (eq. 15-16): Q_SC drops with the contact area
    s1 = np.linspace(0, TABLE2["area"], 50)
    assert np.all(np.diff(tr.q_sc(tr.c_con(s1))) < 0)
    # Supp. Note 1: on contact C_Air << C_Con
    assert tr.c_air(tr.air_gap) < 0.05 * tr.c_con(TABLE2["area"])
    # the derivative used for I = dQ/dt (eq. 17) is the derivative
    c = np.linspace(0, 3e-12, 7)
    h = 1e-18
    assert np.allclose(tr.dq_dch(c), (tr.q_sc(c + h) - tr.q_sc(c - h)) / (2 * h), rtol=1e-5)


def _event(tr, *, landing=False, area=None, t_in=0.01, t_out=0.05, grow=1.5e-3, snap=3e-4, leave=0.02):
    one = lambda v: np.array([v], dtype=float)  # noqa: E731
    return HairEvents(
        t_in=one(t_in), t_out=one(t_out), area=one(TABLE2["area"] if area is None else area),
        landing=np.array([landing]), g0=one(t_in if landing else t_out - grow), t_grow=one(grow),
        tau=one(0.02), t_app=one(0.02), t_leave=one(leave), snap=one(snap), charge_scale=one(1.0),
        x=one(50.0), y=one(50.0), force=one(1.0), gesture=np.array([0]), contact=np.array([0]),
        hair_i=np.array([0]), hair_j=np.array([0]))


def test_a_full_contact_release_moves_the_charge_table_2_predicts():
    tr = Tribo.from_profile(default_profile())
    # a landing finger: full contact long before the release, so the release's lobe is the whole charge
    ev = _event(tr, landing=True, grow=5e-3)
    # computed here from the printed numbers, not from the model's functions
    k = 1 / TABLE2["c_d"] + 1 / TABLE2["c_e"]
    c_con = EPS0 * TABLE2["eps_r"] * TABLE2["area"] / TABLE2["d1"]
    c_air = EPS0 * tr.area / tr.air_gap
    qs = TABLE2["sigma"] * TABLE2["area"]
    dq = qs / (1 + c_air * k) - qs / (1 + (c_air + c_con) * k)
    assert 15e-12 < dq < 20e-12  # ~17 pC of the 80 pC sigma S
    t = np.linspace(ev.t_out[0] - 2e-3, ev.t_out[0] + 2e-3, 40001)
    i = ev.current(0, t, tr)
    pos = i > 0
    assert trapezoid(np.where(pos, i, 0), t) == pytest.approx(dq, rel=0.01)  # the release lobe
    t = np.linspace(ev.t_in[0], ev.t_in[0] + 5e-3, 40001)
    assert trapezoid(ev.current(0, t, tr), t) == pytest.approx(-dq, rel=0.01)  # the contact lobe
    # the spike: a Gaussian lobe of the snap's sigma, peaking at the release
    tp, ip = ev.release_peaks(tr)
    assert abs(tp[0] - ev.t_out[0]) < 0.3e-3
    assert ip[0] == pytest.approx(dq / (math.sqrt(2 * math.pi) * 3e-4), rel=0.15)
    # through R_ex = 1 MOhm: ~20 mV summed over the four electrodes
    assert 10e-3 < ip[0] * 1e6 < 40e-3


def test_every_event_returns_its_charge():
    """Approach, contact, release, leave: the charge ends where it started (zero net current)."""
    tr = Tribo.from_profile(default_profile())
    for ev in (_event(tr), _event(tr, landing=True, t_out=0.3, grow=0.05)):
        t = np.linspace(ev.t_in[0] - 0.03, ev.t_out[0] + 0.03, 400001)
        i = ev.current(0, t, tr)
        scale = trapezoid(np.abs(i), t)
        assert abs(trapezoid(i, t)) < 1e-4 * scale
        assert i.min() < 0 < i.max()  # the charge drops at contact and comes back at release


def test_simulated_pulses_have_table_2_magnitudes_and_reach_the_electrodes_through_r_ex():
    prof = default_profile()
    sc = scenario_from_data({"seed": 4, "region": [30, 30, 70, 70], "session": [
        {"rest": 0.3}, {"gesture": "press", "emotion": "neutral", "duration": 5},
        {"gesture": "stroke", "emotion": "positive", "duration": 8}]}, file="s", lines=YamlLines())
    sim = Simulation(prof, sc, artefacts=Artefacts.none())
    s = sim.session(0)
    clean = sim.clean(0, sim.pass_length)
    rel = s.pulses.select(s.pulses.phase == "release")
    assert len(rel) > 20
    tr = Tribo.from_profile(prof)
    q_max = tr.release_charge(tr.area) * (1 + 4 * prof.hairs.charge_variability)
    assert np.all((rel.charge > 0) & (rel.charge < q_max))
    assert np.all(rel.current < q_max / (math.sqrt(2 * math.pi) * prof.hairs.snap))
    # the four electrode voltages at each spike add up to I R_ex (Kirchhoff, eq. 18)
    k = np.rint(rel.t * sim.rate).astype(int)
    lone = np.r_[np.diff(rel.t) > 0.01, True] & np.r_[True, np.diff(rel.t) > 0.01]
    got = clean[k[lone]].sum(axis=1)
    assert np.allclose(got, rel.current[lone] * prof.adc.r_ex, rtol=0.05)
    assert 1e-3 < np.median(got) < 20e-3  # mV-sized pulses
