//! One square tile of `T x T` cells: a slot index over its cells and paged cell records.
//!
//! Only observed cells own a record, so memory follows the observed cells: a tile costs a
//! fixed index of `T^2` slots (2 bytes each for `T <= 255`, else 4) plus one record per
//! observed cell, allocated in pages of [`PAGE_RECORDS`] records (no reallocation, no copy).

use super::record::{Layout, RecordShape};

/// Records per allocation page.
pub const PAGE_RECORDS: usize = 64;

/// Cell -> slot + 1 (0 = no record), narrow when the tile is small enough.
#[derive(Clone, Debug)]
enum SlotIndex {
    Narrow(Box<[u16]>),
    Wide(Box<[u32]>),
}

impl SlotIndex {
    fn new(cells: usize) -> Self {
        if cells <= usize::from(u16::MAX) {
            SlotIndex::Narrow(vec![0; cells].into_boxed_slice())
        } else {
            SlotIndex::Wide(vec![0; cells].into_boxed_slice())
        }
    }

    #[inline]
    fn get(&self, local: usize) -> u32 {
        match self {
            SlotIndex::Narrow(v) => u32::from(v[local]),
            SlotIndex::Wide(v) => v[local],
        }
    }

    #[inline]
    fn set(&mut self, local: usize, value: u32) {
        match self {
            // a narrow index is only built for tiles with at most u16::MAX cells
            SlotIndex::Narrow(v) => v[local] = value as u16,
            SlotIndex::Wide(v) => v[local] = value,
        }
    }

    fn bytes(&self) -> usize {
        match self {
            SlotIndex::Narrow(v) => v.len() * 2,
            SlotIndex::Wide(v) => v.len() * 4,
        }
    }

    fn len(&self) -> usize {
        match self {
            SlotIndex::Narrow(v) => v.len(),
            SlotIndex::Wide(v) => v.len(),
        }
    }
}

#[derive(Clone, Debug)]
pub struct Tile {
    /// Tile coordinates: cells `tx * T .. (tx + 1) * T` in x, likewise in y.
    pub tx: i64,
    pub ty: i64,
    index: SlotIndex,
    pages: Vec<Box<[u64]>>,
    len: usize,
    /// (local cell, landmark id > 0), sorted by local cell.
    instances: Vec<(u32, i32)>,
}

impl Tile {
    pub fn new(tx: i64, ty: i64, cells: usize) -> Self {
        Tile {
            tx,
            ty,
            index: SlotIndex::new(cells),
            pages: Vec::new(),
            len: 0,
            instances: Vec::new(),
        }
    }

    /// Number of observed cells (records).
    pub fn len(&self) -> usize {
        self.len
    }

    #[inline]
    pub fn slot(&self, local: usize) -> Option<usize> {
        match self.index.get(local) {
            0 => None,
            s => Some(s as usize - 1),
        }
    }

    #[inline(always)]
    pub fn record<S: RecordShape>(&self, shape: S, slot: usize) -> &[u64] {
        let w = shape.words();
        let off = (slot % PAGE_RECORDS) * w;
        &self.pages[slot / PAGE_RECORDS][off..off + w]
    }

    #[inline(always)]
    pub fn record_mut<S: RecordShape>(&mut self, shape: S, slot: usize) -> &mut [u64] {
        let w = shape.words();
        let off = (slot % PAGE_RECORDS) * w;
        &mut self.pages[slot / PAGE_RECORDS][off..off + w]
    }

    /// The slot of `local`, creating a zeroed record if the cell had none (`true` = created).
    #[inline(always)]
    pub fn slot_or_insert<S: RecordShape>(&mut self, shape: S, local: usize) -> (usize, bool) {
        if let Some(s) = self.slot(local) {
            return (s, false);
        }
        let slot = self.len;
        if slot.is_multiple_of(PAGE_RECORDS) {
            self.pages
                .push(vec![0u64; PAGE_RECORDS * shape.words()].into_boxed_slice());
        }
        self.len += 1;
        // slot + 1 <= cells of the tile, which fits the index's width
        self.index.set(local, (slot + 1) as u32);
        (slot, true)
    }

    /// Observed cells in increasing local order: (local, slot).
    pub fn cells(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..self.index.len()).filter_map(move |local| self.slot(local).map(|s| (local, s)))
    }

    /// The landmark id of a cell (0 = none).
    pub fn instance(&self, local: usize) -> i32 {
        match self
            .instances
            .binary_search_by_key(&(local as u32), |e| e.0)
        {
            Ok(i) => self.instances[i].1,
            Err(_) => 0,
        }
    }

    /// Keep the smallest positive landmark id seen in a cell.
    pub fn add_instance(&mut self, local: usize, id: i32) {
        if id <= 0 {
            return;
        }
        match self
            .instances
            .binary_search_by_key(&(local as u32), |e| e.0)
        {
            Ok(i) => self.instances[i].1 = self.instances[i].1.min(id),
            Err(i) => self.instances.insert(i, (local as u32, id)),
        }
    }

    /// Replace every stored landmark id by `rename(id)` (the cells stay sorted).
    pub fn rename_instances(&mut self, rename: impl Fn(i32) -> i32) {
        for entry in &mut self.instances {
            entry.1 = rename(entry.1);
        }
    }

    pub fn instances(&self) -> &[(u32, i32)] {
        &self.instances
    }

    /// Bytes this tile owns on the heap (index, record pages, instance list).
    pub fn heap_bytes(&self, layout: &Layout) -> usize {
        self.index.bytes()
            + self.pages.len() * PAGE_RECORDS * layout.words * 8
            + self.pages.capacity() * std::mem::size_of::<Box<[u64]>>()
            + self.instances.capacity() * std::mem::size_of::<(u32, i32)>()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_are_dense_and_stable() {
        let layout = Layout::new(4);
        for cells in [64usize, 70_000] {
            let mut t = Tile::new(0, 0, cells);
            let locals = [5usize, 3, cells - 1, 5, 0];
            let mut seen = vec![];
            for &l in &locals {
                seen.push(t.slot_or_insert(layout, l));
            }
            assert_eq!(
                seen,
                vec![(0, true), (1, true), (2, true), (0, false), (3, true)]
            );
            assert_eq!(t.len(), 4);
            let order: Vec<_> = t.cells().collect();
            assert_eq!(order, vec![(0, 3), (3, 1), (5, 0), (cells - 1, 2)]);
        }
    }

    #[test]
    fn pages_grow_without_moving_records() {
        let layout = Layout::new(3);
        let mut t = Tile::new(0, 0, 4096);
        for l in 0..200 {
            let (s, _) = t.slot_or_insert(layout, l);
            t.record_mut(layout, s)[0] = l as u64;
        }
        for l in 0..200 {
            assert_eq!(t.record(layout, t.slot(l).unwrap())[0], l as u64);
        }
        assert_eq!(t.pages.len(), 200usize.div_ceil(PAGE_RECORDS));
    }

    #[test]
    fn instance_keeps_smallest_id() {
        let mut t = Tile::new(0, 0, 16);
        t.add_instance(3, 7);
        t.add_instance(3, 4);
        t.add_instance(3, 9);
        t.add_instance(1, 2);
        t.add_instance(2, 0);
        assert_eq!((t.instance(3), t.instance(1), t.instance(2)), (4, 2, 0));
    }
}
