"""Reproductions of the paper's figures (``penndyn reproduce table1|fig5|fig6|fig8|fig9``),
the benchmark of real arms (``penndyn reproduce arms``) and the noise study
(``penndyn reproduce noise``); the benchmark of real robot logs (``reproduce real``);
Fig. 1 with the firmware in the loop (``fig1-pil``)."""

from penndyn.reproduce.arms import reproduce_arms
from penndyn.reproduce.fig1_pil import reproduce_fig1_pil
from penndyn.reproduce.fig5 import reproduce_fig5
from penndyn.reproduce.fig6 import reproduce_fig6
from penndyn.reproduce.fig8 import reproduce_fig8
from penndyn.reproduce.noise import reproduce_noise
from penndyn.reproduce.real import reproduce_real
from penndyn.reproduce.table1 import reproduce_table1

__all__ = [
    "reproduce_arms",
    "reproduce_fig1_pil",
    "reproduce_fig5",
    "reproduce_fig6",
    "reproduce_fig8",
    "reproduce_noise",
    "reproduce_real",
    "reproduce_table1",
]
