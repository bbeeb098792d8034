"""Console scripts of the package: each parses its arguments, calls the layers below and prints.

The top layer: may import every other layer; nothing imports it.
"""
