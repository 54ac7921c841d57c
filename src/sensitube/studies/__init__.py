"""Studies: the case study's validation, residual and planning campaigns (Config -> Result)."""
