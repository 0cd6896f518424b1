"""``python cli.py ARGS`` is the same as ``tofmap ARGS``."""
from tofmap.cli import main

if __name__ == "__main__":
    main()
