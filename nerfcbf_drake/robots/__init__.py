"""The robots: the filter's batched models, the Drake plants that step them, and (`robot`)
robots whose full dynamics track a simplified top-level model through a low-level controller."""
