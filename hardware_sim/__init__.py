"""The simulated scanning bench: GRBL turntable firmware on a pty, a depth camera, test parts.

Never imports ``acquisition``.
"""
