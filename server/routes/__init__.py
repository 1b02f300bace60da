"""One router per resource: health, library metadata, stance plans, flight plans, docs."""
