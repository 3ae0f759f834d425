"""topogpt command line: `python cli.py {fit,validate,test,predict} --config <yaml> [--dotted.overrides]`."""

from topogpt.cli import main

if __name__ == "__main__":
    main()
