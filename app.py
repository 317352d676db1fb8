"""hybridviz: run ``python app.py`` to start the browser app, ``python app.py --help`` for the rest."""

import sys

from hybridviz.cli import main

if __name__ == "__main__":
    sys.exit(main())
