"""slowkinks: test-bench videos of viscoelastic kirigami to trustworthy physics."""

__version__ = "0.1.0"
