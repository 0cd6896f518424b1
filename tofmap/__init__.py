"""tofmap: offline mapping from a ToF camera and drone navdata."""
__version__ = "0.1.0"


def __getattr__(name: str):
    # imported on first use, so that `import tofmap` stays light (the CLI imports it)
    if name in ("load_run", "compare_runs"):
        from tofmap.inspect import run

        return getattr(run, name)
    if name in ("register", "Run"):
        from tofmap import pipeline

        return getattr(pipeline, name)
    if name == "RunConfig":
        from tofmap.config import RunConfig

        return RunConfig
    raise AttributeError(f"module 'tofmap' has no attribute {name!r}")
