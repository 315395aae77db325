"""Files shipped with nanocal: the thesis rig's model (thesis_rig.toml), the virtual rig (virtual_rig.toml)
the measured cross-coupling of Table 7.1 (table_7_1.csv) and the real Silverbox record
(silverbox_schroeder80mV.csv.gz, see data/README.md) that nanocal bench uses."""

__all__ = []
