"""A bounded memo of compiled programs: repeated runs of a config in one process reuse them
(tests share them), and a long-lived process (a notebook sweeping many configs) keeps only
the `maxsize` most recently used."""

import collections


class Memo:
  """Least-recently-used `key -> value`, at most `maxsize` entries (the oldest dropped)."""

  def __init__(self, maxsize: int = 4):
    self.maxsize = maxsize
    self.items: collections.OrderedDict = collections.OrderedDict()

  def get(self, key, make):
    """The value of `key`, made by `make()` when absent."""
    if key in self.items:
      self.items.move_to_end(key)
    else:
      self.items[key] = make()
      while len(self.items) > self.maxsize:
        self.items.popitem(last=False)
    return self.items[key]

  def clear(self) -> None:
    self.items.clear()
