"""Shared numerics of the controllers: the one CasADi model of the plant, code generation and
zero-copy calls of CasADi Functions, and the on-disk cache.  The bottom layer of the library."""
