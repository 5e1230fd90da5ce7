"""piezoctl.codegen: codegen stage of the piezoctl pipeline."""
