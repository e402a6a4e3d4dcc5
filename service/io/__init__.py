"""Reading inputs (images, masks, datasets) and writing the outputs of a match."""
