"""The slave daemon (bedside Pi): receives framed steps, compensates them, drives the motors,
acknowledges each completed step with the measured position."""
