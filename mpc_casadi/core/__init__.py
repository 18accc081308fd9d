"""Core layer: errors, statuses, validation, CasADi models, linear models, constraints, dynamics."""
