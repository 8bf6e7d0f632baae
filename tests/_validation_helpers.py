"""A custom dataset factory without the optional ``demos`` argument (validation-split errors)."""

from prism.data.sampler import HistoryDataset


def AllDemosDataset(path, **kwargs):  # noqa: N802 - used as 'module:callable' like a class
    if "demos" in kwargs:
        raise TypeError("AllDemosDataset() got an unexpected keyword argument 'demos'")
    return HistoryDataset(path, **kwargs)
