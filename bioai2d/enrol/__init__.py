"""Enrolment (``bioai2d collect``): labelled sessions of the seed's protocol on your own pad.

* :mod:`.protocol`: the protocol file (YAML, pydantic, FILE:LINE errors) and a participant's trial plan;
* :mod:`.session`: the session as a pure state machine (no asyncio, no I/O) and its record,
  kept on disk as ``ID.session.json`` with the labels CSV of each recording derived from it;
* :mod:`bioai2d.collect_cmd`: the thin async/terminal adapter that runs it on a scene.
"""
