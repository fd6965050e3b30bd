"""pamp: partial adversarial motion priors for cart pushing with a Go2 + WidowX AI legged manipulator."""

__version__ = "0.1.0"
