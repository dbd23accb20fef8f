"""What every service shares: settings, Redis queue + blob store, model store, codecs, health,
metrics, logs (docs/architecture.md code rule 10: written once, here)."""
