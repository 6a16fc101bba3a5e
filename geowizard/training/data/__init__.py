"""Training samples in the toolkit's conventions and the reference trainer's transforms (spec §3.3–§3.4, R3)."""
