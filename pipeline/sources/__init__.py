"""Dataset layouts -> source index (one planned sample per row). Sources never decode images."""
