"""``dfd simulate``: rendered acquisition dumps with their ground truth."""
