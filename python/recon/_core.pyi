"""Type stubs for the compiled extension ``recon._core`` (thin bindings over the Rust cores)."""

__version__: str
