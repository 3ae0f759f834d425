"""topogpt: TopoGPT, generative lane topology reasoning with an autoregressive model and a geometry prior."""

__version__ = "0.1.0"
