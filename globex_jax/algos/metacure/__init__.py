"""MetaCURE (Zhang et al., ICML 2021) and the trainer it shares with GLOBEX-MetaCURE (SPEC_METACURE.md)."""
