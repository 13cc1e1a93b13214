"""Tools around the experiments: rendering a policy (``visualize``), rl-zoo3 glue (``zoo``) and
the CMA-ES baseline of the direct-search studies (``cma_es``)."""
