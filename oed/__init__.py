"""oed: time-domain optimal experiment design for human postural control."""
__version__ = "0.3.0"
