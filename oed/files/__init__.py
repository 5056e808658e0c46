"""Files: atomic writes, the CSV and JSON formats, and output sets committed as a whole with a manifest."""
