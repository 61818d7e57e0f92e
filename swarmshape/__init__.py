"""swarmshape: leaderless swarm formation control, one process per robot over zenoh."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("swarmshape")
except PackageNotFoundError:  # running from a checkout that was never installed
    __version__ = "0+unknown"
