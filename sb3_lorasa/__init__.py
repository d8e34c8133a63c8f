"""sb3-lorasa: Low-Rank Agent-Specific Adaptation (LoRASA) for multi-agent RL."""

__version__ = "0.1.0"
