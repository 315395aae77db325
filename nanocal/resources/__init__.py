"""Files shipped with nanocal: the thesis rig's model (thesis_rig.toml), the virtual rig (virtual_rig.toml)
and the measured cross-coupling of Table 7.1 (table_7_1.csv)."""

__all__ = []
