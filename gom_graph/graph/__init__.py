"""Factor-graph back-end: keys, data association, the alternation (``backend``) and the host
plug-in (``plugin``). Import the sub-modules directly; this package imports nothing heavy."""
