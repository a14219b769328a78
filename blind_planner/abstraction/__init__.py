"""The tile abstraction: the published document (``document``: tiles, facet labels, blind actions,
the policy) and the builder that makes it from the partition and the identified models (``builder``).

Imports ``geometry``, ``models``, ``reach``, ``blind``, ``scenario`` and ``errors``.
"""
