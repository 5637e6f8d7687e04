"""The robots: the filter's batched models and the Drake plants that step them."""
