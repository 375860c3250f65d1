"""ARiADNE baseline: discrete soft actor-critic on the DARE graph encoder."""
