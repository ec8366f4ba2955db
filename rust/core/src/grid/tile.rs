//! One square tile of `T x T` cells: a slot index over its cells and paged cell records.
//!
//! Only observed cells own a record, so memory follows the observed cells: a tile costs a
//! fixed index of `T^2` slots (2 bytes each for `T <= 255`, else 4) plus one record per
//! observed cell, allocated in pages of [`PAGE_RECORDS`] records (no reallocation, no copy).
//!
//! The records and the tile's landmark ids ([`Instances`]) are two copy-on-write parts
//! ([`Tile`]), so a clone that only renames ids copies the small list, not the records.

use std::sync::Arc;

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

/// The records of a tile's observed cells: slot index and record pages.
#[derive(Clone, Debug)]
pub struct Records {
    index: SlotIndex,
    pages: Vec<Box<[u64]>>,
    len: usize,
}

impl Records {
    fn new(cells: usize) -> Self {
        Records {
            index: SlotIndex::new(cells),
            pages: Vec::new(),
            len: 0,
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

    /// Bytes on the heap: index and record pages (not the allocation of `self`).
    fn heap_bytes(&self, layout: &Layout) -> usize {
        self.index.bytes()
            + self.pages.len() * PAGE_RECORDS * layout.words * 8
            + self.pages.capacity() * std::mem::size_of::<Box<[u64]>>()
    }
}

/// A tile's landmark ids: (local cell, landmark id > 0), sorted by local cell.
#[derive(Clone, Debug, Default)]
pub struct Instances(Vec<(u32, i32)>);

impl Instances {
    /// The landmark id of a cell (0 = none).
    pub fn get(&self, local: usize) -> i32 {
        match self.0.binary_search_by_key(&(local as u32), |e| e.0) {
            Ok(i) => self.0[i].1,
            Err(_) => 0,
        }
    }

    /// Keep the smallest positive landmark id seen in a cell.
    #[inline]
    pub fn add(&mut self, local: usize, id: i32) {
        if id <= 0 {
            return;
        }
        match self.0.binary_search_by_key(&(local as u32), |e| e.0) {
            Ok(i) => self.0[i].1 = self.0[i].1.min(id),
            Err(i) => self.0.insert(i, (local as u32, id)),
        }
    }

    /// Replace every stored landmark id by `rename(id)` (the cells stay sorted).
    pub fn rename(&mut self, rename: impl Fn(i32) -> i32) {
        for entry in &mut self.0 {
            entry.1 = rename(entry.1);
        }
    }
}

/// A tile's instance list opened for writing on its first write only: a tile that a
/// frame gives no landmark id keeps sharing its list, and the uniqueness check of
/// [`Arc::make_mut`] runs once per tile per call, not once per point.
pub struct InstancesMut<'a> {
    shared: Option<&'a mut Arc<Instances>>,
    own: Option<&'a mut Instances>,
}

impl InstancesMut<'_> {
    /// [`Instances::add`], copying a shared list first (once).
    #[inline]
    pub fn add(&mut self, local: usize, id: i32) {
        if id <= 0 {
            return;
        }
        if self.own.is_none() {
            self.own = self.shared.take().map(Arc::make_mut);
        }
        if let Some(list) = self.own.as_deref_mut() {
            list.add(local, id);
        }
    }
}

/// One tile: its records and its instance list, each behind its own reference.
///
/// Both parts are copy-on-write ([`Arc::make_mut`] on write): cloning a tile clones two
/// references, and a part is copied only when one of the tiles holding it writes it. So
/// renaming landmark ids on a shared tile copies its instance list, not its record pages.
#[derive(Clone, Debug)]
pub struct Tile {
    /// Tile coordinates: cells `tx * T .. (tx + 1) * T` in x, likewise in y.
    pub tx: i64,
    pub ty: i64,
    records: Arc<Records>,
    instances: Arc<Instances>,
}

impl Tile {
    pub fn new(tx: i64, ty: i64, cells: usize) -> Self {
        Tile {
            tx,
            ty,
            records: Arc::new(Records::new(cells)),
            instances: Arc::new(Instances::default()),
        }
    }

    /// The records for writing, copied first if another tile shares them.
    pub fn records_mut(&mut self) -> &mut Records {
        Arc::make_mut(&mut self.records)
    }

    /// The instance list for writing, copied first if another tile shares it.
    pub fn instances_mut(&mut self) -> &mut Instances {
        Arc::make_mut(&mut self.instances)
    }

    /// The records for writing (copied now if shared) and the instance list, copied on its
    /// first write if shared.
    pub fn parts_mut(&mut self) -> (&mut Records, InstancesMut<'_>) {
        (
            Arc::make_mut(&mut self.records),
            InstancesMut {
                shared: Some(&mut self.instances),
                own: None,
            },
        )
    }

    /// Whether both tiles hold the same records / the same instance list (copy-on-write
    /// tests).
    #[cfg(test)]
    pub fn shares(&self, other: &Tile) -> (bool, bool) {
        (
            Arc::ptr_eq(&self.records, &other.records),
            Arc::ptr_eq(&self.instances, &other.instances),
        )
    }

    /// Number of observed cells (records).
    pub fn len(&self) -> usize {
        self.records.len()
    }

    #[inline]
    pub fn slot(&self, local: usize) -> Option<usize> {
        self.records.slot(local)
    }

    #[inline(always)]
    pub fn record<S: RecordShape>(&self, shape: S, slot: usize) -> &[u64] {
        self.records.record(shape, slot)
    }

    /// Observed cells in increasing local order: (local, slot).
    pub fn cells(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.records.cells()
    }

    /// The landmark id of a cell (0 = none).
    pub fn instance(&self, local: usize) -> i32 {
        self.instances.get(local)
    }

    /// (local cell, landmark id > 0), sorted by local cell.
    pub fn instances(&self) -> &[(u32, i32)] {
        &self.instances.0
    }

    /// Bytes of the tile's two heap parts: each part's allocation (beside its `Arc`'s two
    /// reference counts) and what it owns (index, record pages, instance list). A part
    /// shared with another tile is counted in full by each.
    pub fn heap_bytes(&self, layout: &Layout) -> usize {
        let counts = 2 * std::mem::size_of::<usize>();
        std::mem::size_of::<Records>()
            + counts
            + self.records.heap_bytes(layout)
            + std::mem::size_of::<Instances>()
            + counts
            + self.instances.0.capacity() * std::mem::size_of::<(u32, i32)>()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_are_dense_and_stable() {
        let layout = Layout::new(4);
        for cells in [64usize, 70_000] {
            let mut t = Records::new(cells);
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
        let mut t = Records::new(4096);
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
        let mut t = Instances::default();
        t.add(3, 7);
        t.add(3, 4);
        t.add(3, 9);
        t.add(1, 2);
        t.add(2, 0);
        assert_eq!((t.get(3), t.get(1), t.get(2)), (4, 2, 0));
    }

    #[test]
    fn clone_shares_both_parts_until_each_is_written() {
        let layout = Layout::new(2);
        let mut a = Tile::new(0, 0, 16);
        {
            let (records, mut instances) = a.parts_mut();
            let (s, _) = records.slot_or_insert(layout, 3);
            records.record_mut(layout, s)[0] = 9;
            instances.add(3, 5);
        }
        let mut b = a.clone();
        assert_eq!(b.shares(&a), (true, true));
        // renaming copies the list only
        b.instances_mut().rename(|id| id + 1);
        assert_eq!(b.shares(&a), (true, false));
        assert_eq!((a.instance(3), b.instance(3)), (5, 6));
        // records written, no landmark id given: the list is not opened
        let mut c = a.clone();
        {
            let (records, mut instances) = c.parts_mut();
            records.slot_or_insert(layout, 4);
            instances.add(4, 0);
        }
        assert_eq!(c.shares(&a), (false, true));
        assert_eq!((a.len(), c.len()), (1, 2));
        // the first id copies the shared list, later ones write the copy
        {
            let (_, mut instances) = c.parts_mut();
            instances.add(4, 7);
            instances.add(3, 2);
        }
        assert_eq!(c.shares(&a), (false, false));
        assert_eq!(c.instances(), &[(3, 2), (4, 7)]);
        assert_eq!(a.instances(), &[(3, 5)]);
        assert_eq!(a.record(layout, 0)[0], 9);
    }
}
