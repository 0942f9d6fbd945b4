"""The experiments layer: what is run to judge the library, and what writes docs/*.md.

* closed-loop benchmark and its store, tables and referee agreement (:mod:`.benchmark`,
  :mod:`.store`, :mod:`.tables`, :mod:`.agreement`), the decision benchmark
  (:mod:`.decision`) and its scene selection (:mod:`.scenes`), closed-loop renders
  (:mod:`.render`);
* model training and open-loop evaluation (:mod:`.train`, :mod:`.openloop`);
* the data summary of docs/DATA.md (:mod:`.data_stats`).

The library below it (scene -> proposal -> refiner -> plan -> simulator -> metrics) never
imports it; the CLI (``diffusearch benchmark | decide | render | train | eval-openloop |
data-stats``) dispatches here.
"""
