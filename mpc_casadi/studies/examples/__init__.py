"""Example studies: TOML specs and the case factories they name."""
