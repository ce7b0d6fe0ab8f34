"""Priority maps: from orthomosaics, masks and vegetation indices, and the synthetic orchard."""
