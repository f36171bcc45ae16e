import sys

from hksmooth_cli.main import main

if __name__ == "__main__":  # a guard: the spawned processes of a local Dask cluster import this module again
    sys.exit(main())
