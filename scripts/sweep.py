"""Thin wrapper: see `topogpt.tools.sweep`."""

from topogpt.tools.sweep import main

if __name__ == "__main__":
    main()
