"""Model-mismatch benchmark: MuJoCo traces made independently of featloc's model (see ../README.md)."""
