"""Control, pure: the linear model, the design (LQR, Kalman gain), the estimator, the sample and innovation
monitors, the controller's cycle and state machine. Imports neither python-can nor cantools."""
