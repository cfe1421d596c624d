"""Template surface system (§8): the template skin's factorised curve-Poisson system."""
