"""The implementation of anticipax. Nothing here is public API: import from :mod:`anticipax`."""
