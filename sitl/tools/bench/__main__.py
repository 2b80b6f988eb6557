"""`python -m sitl.tools.bench ...`, as `lpvftc bench ...`."""
import sys

from companion.cli import main

sys.exit(main(["bench", *sys.argv[1:]]))
