"""toolsight services: thin FastAPI apps over `toolsight`, a Redis queue and a model store.

`services` imports `toolsight`, never the reverse (docs/architecture.md code rule 1).
Contract: `.notes/services_spec.md`.
"""
