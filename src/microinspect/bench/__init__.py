"""Benchmark programs behind ``microinspect bench``: each prints a table and one JSON line."""

import math

import click


class FiniteFloatRange(click.FloatRange):
    """A ``click.FloatRange`` that also refuses NaN (which passes every range comparison) as the usage error
    of an out-of-range value."""

    def convert(self, value, param, ctx):
        x = super().convert(value, param, ctx)
        if math.isnan(x):
            self.fail(f"{value!r} is not a number in the range {self._describe_range()}.", param, ctx)
        return x
