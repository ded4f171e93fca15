"""The physics of one analysis: elements, the multi-material law, the filter, the Darcy pressure load, assembly,
the cost functions and the sealing check."""
