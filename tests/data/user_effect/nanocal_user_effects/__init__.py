"""A user's own effect package for nanocal (tests): it adds effects through the entry-point group
``nanocal.effects``, as any installed package may."""
