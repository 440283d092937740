"""The station's hands and eyes: turntable, cameras, scan sessions, registration, the CLI."""
