"""bioai2d: realtime daemon for the BioAI2 hairy triboelectric touch pad."""

__version__ = "0.1.0"
PROTOCOL_VERSION = 1
