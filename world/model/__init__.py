"""The formation model: unicycle, plant, reference, errors (2), index (18), scenario, record."""
