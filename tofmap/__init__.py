"""tofmap: offline mapping from a ToF camera and drone navdata."""
__version__ = "0.1.0"

#: the public names and the modules they come from, imported on first use so that
#: `import tofmap` stays light (the CLI imports it)
_PUBLIC = {
    "register": "tofmap.pipeline", "Run": "tofmap.pipeline", "RunConfig": "tofmap.config",
    "open_recording": "tofmap.read.recording", "load_run": "tofmap.inspect.run", "compare_runs": "tofmap.inspect.run",
}
__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str):
    if name in _PUBLIC:
        import importlib

        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'tofmap' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
