"""The labelling page in the browser (``pcal annotate --serve``)."""
