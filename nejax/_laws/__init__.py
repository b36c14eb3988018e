"""Agent laws: the interface (`AbstractLaw`, `Plant`), the paper's law (`Agents`) and its gains."""
