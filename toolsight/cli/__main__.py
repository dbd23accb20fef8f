"""`python -m toolsight.cli`: the `toolsight` command."""

from toolsight.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
