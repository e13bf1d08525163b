"""The stock stages: thin adapters from the plugin contract to the kernels in bioai2d."""
