"""swarmshape: leaderless swarm formation control, one process per robot over zenoh."""


def __getattr__(name: str) -> str:
    """``__version__``, read from the installed package's metadata only when asked: importlib.metadata (and the
    email parser it pulls in) would cost every agent process memory and start-up time it does not need."""
    if name != "__version__":
        raise AttributeError(f"module 'swarmshape' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("swarmshape")
    except PackageNotFoundError:  # running from a checkout that was never installed
        return "0+unknown"
