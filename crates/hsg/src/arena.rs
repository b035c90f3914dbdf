//! A generational arena with typed handles (after rapier's `Arena`).
//!
//! A slot freed by `remove` is reused with a bumped generation, so a handle kept from before
//! the removal no longer resolves: stale handles fail instead of aliasing a new value.

use std::fmt;
use std::marker::PhantomData;

/// A typed handle into an [`Arena<T>`]: slot index (low 32 bits) and generation (high 32 bits).
#[repr(transparent)]
pub struct Handle<T> {
    raw: u64,
    _marker: PhantomData<fn() -> T>,
}

impl<T> Handle<T> {
    fn new(index: u32, generation: u32) -> Self {
        Handle { raw: (u64::from(generation) << 32) | u64::from(index), _marker: PhantomData }
    }
    /// The slot index.
    pub fn index(self) -> u32 {
        (self.raw & 0xffff_ffff) as u32
    }
    /// The slot's generation when the handle was made.
    pub fn generation(self) -> u32 {
        (self.raw >> 32) as u32
    }
    /// The packed bits (index | generation << 32).
    pub fn to_bits(self) -> u64 {
        self.raw
    }
}

// Manual impls: derives would demand `T: Clone` etc.
impl<T> Clone for Handle<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Handle<T> {}
impl<T> PartialEq for Handle<T> {
    fn eq(&self, other: &Self) -> bool {
        self.raw == other.raw
    }
}
impl<T> Eq for Handle<T> {}
impl<T> PartialOrd for Handle<T> {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl<T> Ord for Handle<T> {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.raw.cmp(&other.raw)
    }
}
impl<T> std::hash::Hash for Handle<T> {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        self.raw.hash(state);
    }
}
impl<T> fmt::Debug for Handle<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Handle({}v{})", self.index(), self.generation())
    }
}

#[derive(Debug, Clone)]
enum Slot<T> {
    Occupied { generation: u32, value: T },
    Free { generation: u32, next_free: Option<u32> },
}

/// Values in slots, addressed by generational [`Handle`]s.
#[derive(Debug, Clone)]
pub struct Arena<T> {
    slots: Vec<Slot<T>>,
    free_head: Option<u32>,
    len: usize,
}

impl<T> Default for Arena<T> {
    fn default() -> Self {
        Arena { slots: Vec::new(), free_head: None, len: 0 }
    }
}

impl<T> Arena<T> {
    /// An empty arena.
    pub fn new() -> Self {
        Self::default()
    }

    /// Number of live values.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether there are no live values.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Stores a value; reuses a freed slot (with a new generation) where one exists.
    pub fn insert(&mut self, value: T) -> Handle<T> {
        self.len += 1;
        if let Some(index) = self.free_head
            && let Some(slot) = self.slots.get_mut(index as usize)
            && let Slot::Free { generation, next_free } = *slot
        {
            let generation = generation.wrapping_add(1);
            self.free_head = next_free;
            *slot = Slot::Occupied { generation, value };
            return Handle::new(index, generation);
        }
        let index = u32::try_from(self.slots.len()).unwrap_or(u32::MAX);
        self.slots.push(Slot::Occupied { generation: 0, value });
        Handle::new(index, 0)
    }

    /// The value of a live handle.
    pub fn get(&self, h: Handle<T>) -> Option<&T> {
        match self.slots.get(h.index() as usize)? {
            Slot::Occupied { generation, value } if *generation == h.generation() => Some(value),
            _ => None,
        }
    }

    /// The value of a live handle, mutably.
    pub fn get_mut(&mut self, h: Handle<T>) -> Option<&mut T> {
        match self.slots.get_mut(h.index() as usize)? {
            Slot::Occupied { generation, value } if *generation == h.generation() => Some(value),
            _ => None,
        }
    }

    /// Removes and returns the value; the handle (and every copy of it) goes stale.
    pub fn remove(&mut self, h: Handle<T>) -> Option<T> {
        let slot = self.slots.get_mut(h.index() as usize)?;
        match slot {
            Slot::Occupied { generation, .. } if *generation == h.generation() => {
                let freed = Slot::Free { generation: *generation, next_free: self.free_head };
                let old = std::mem::replace(slot, freed);
                self.free_head = Some(h.index());
                self.len -= 1;
                match old {
                    Slot::Occupied { value, .. } => Some(value),
                    Slot::Free { .. } => None,
                }
            }
            _ => None,
        }
    }

    /// Whether the handle is live.
    pub fn contains(&self, h: Handle<T>) -> bool {
        self.get(h).is_some()
    }

    /// Live values in slot order.
    pub fn iter(&self) -> impl Iterator<Item = (Handle<T>, &T)> {
        self.slots.iter().enumerate().filter_map(|(i, s)| match s {
            Slot::Occupied { generation, value } => Some((Handle::new(i as u32, *generation), value)),
            Slot::Free { .. } => None,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn stale_handles_do_not_alias() {
        let mut a = Arena::new();
        let h1 = a.insert("one");
        let h2 = a.insert("two");
        assert_eq!(a.remove(h1), Some("one"));
        assert_eq!(a.get(h1), None);
        let h3 = a.insert("three");
        assert_eq!(h3.index(), h1.index(), "slot reused");
        assert_ne!(h3, h1);
        assert_eq!(a.get(h1), None, "stale handle must not see the new value");
        assert_eq!(a.get(h3), Some(&"three"));
        assert_eq!(a.get(h2), Some(&"two"));
        assert_eq!(a.remove(h1), None);
        assert_eq!(a.len(), 2);
        assert_eq!(a.iter().map(|(_, v)| *v).collect::<Vec<_>>(), ["three", "two"]);
    }

    #[test]
    fn handle_is_one_word() {
        assert_eq!(std::mem::size_of::<Handle<String>>(), 8);
    }
}
