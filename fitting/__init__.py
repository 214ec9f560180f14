"""Measurements to events and parameters: snap detection, kink speed, lmfit model fits."""
