"""bioai2d: realtime daemon for the BioAI2 hairy triboelectric touch pad."""

import os as _os

# The daemon's linear algebra is on tiny matrices (the spike detector's 46x46
# fit per noise model, the locator's 3x3 and 4x4 ones), where OpenBLAS's thread
# pool costs far more than the work: on 15 s of touched signal the detector took
# 0.80 s of CPU with two BLAS threads and 0.08 s with one. So one BLAS thread
# unless the user sets it; this must happen before numpy is first imported.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
PROTOCOL_VERSION = 1
