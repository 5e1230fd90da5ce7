"""``python -m piezoctl`` == the ``piezoctl`` console script."""
from piezoctl.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
