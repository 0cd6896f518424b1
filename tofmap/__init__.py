"""tofmap: offline mapping from a ToF camera and drone navdata."""
__version__ = "0.1.0"
