"""The catalogue of named information-flow topologies (one TOML file each)."""
