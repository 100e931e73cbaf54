"""GLOBEX-MetaCURE (GLOBEX paper section V-C): MetaCURE with GLOBEX's global-local encoder pair."""
