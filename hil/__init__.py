"""pendulum-hil: the controller side (model, design, protocol, estimator, controller, loop, tools)."""

__version__ = "0.1.0"
