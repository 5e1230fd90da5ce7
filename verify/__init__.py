"""piezoctl.verify: verify stage of the piezoctl pipeline."""
