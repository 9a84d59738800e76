"""Training of learned light models: moved into the library, :mod:`btfcompress.training`.

This folder stays for repository scripts; the wheel does not install it.
"""
