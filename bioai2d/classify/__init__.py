"""Gesture and emotion recognition (issue 5): pure kernels, no asyncio.

* :mod:`.labels` - the 8 gestures x 3 emotions and the 24 joint labels;
* :mod:`.decimate` - a streaming linear-phase FIR decimator (50-600 Hz band kept);
* :mod:`.episodes` - gesture episodes from the spike stream, cut into windows;
* :mod:`.cwt` - the Morlet CWT as an FFT filter bank (docs/classifier.md: why not PyWavelets/fCWT);
* :mod:`.features` - the four image inputs of Supp. Fig. 23a and the waveform input of the baselines;
* :mod:`.model` - an ONNX model file with its embedded metadata, validated at load;
* :mod:`.dataset` - windows with labels from the simulator or from a user's labelled recordings;
* :mod:`.train` (torch, optional) and :mod:`.evaluate` - the ``train`` and ``eval`` commands' work.

The ``classifier`` stage (plugins/classifier.py) is the thin adapter.
"""
