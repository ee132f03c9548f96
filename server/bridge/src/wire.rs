//! Keel's wire types as bytes, for the Zenoh payloads. The bridge carries every sample as
//! the bytes of the type's own `#[repr(C)]` layout (docs/protocol.md), `size_of` of the
//! keel_proto type, so a field added there flows through without a change here. Both bridges
//! must be built from the same keel-proto: a payload of another size is dropped and logged.

use std::mem::size_of;

use keel_proto::{ControlRequest, ControlResponse, DragCommand, Particle, SceneHeader};
use keel_proto::{SceneItem, StateHeader, Stats};

/// A keel_proto wire type that can be read from and written as its bytes.
///
/// # Safety
/// Implemented only for `#[repr(C)]` types of integers, floats and arrays of them, without
/// implicit padding (keel_proto spells padding out as `_reserved` fields, checked by its
/// layout tests): every byte is initialised and every bit pattern is a valid value.
pub unsafe trait Wire: Copy + 'static {}

unsafe impl Wire for Particle {}
unsafe impl Wire for StateHeader {}
unsafe impl Wire for SceneItem {}
unsafe impl Wire for SceneHeader {}
unsafe impl Wire for Stats {}
unsafe impl Wire for ControlRequest {}
unsafe impl Wire for ControlResponse {}
unsafe impl Wire for DragCommand {}

pub fn bytes_of<T: Wire>(v: &T) -> &[u8] {
    // SAFETY: `Wire` types have no padding: all size_of::<T>() bytes are initialised.
    unsafe { std::slice::from_raw_parts(v as *const T as *const u8, size_of::<T>()) }
}

pub fn slice_bytes<T: Wire>(v: &[T]) -> &[u8] {
    // SAFETY: as in `bytes_of`, for each element; a slice has no padding between elements.
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const u8, std::mem::size_of_val(v)) }
}

/// Reads a `T` from exactly its bytes (any alignment); None for another length.
pub fn read<T: Wire>(b: &[u8]) -> Option<T> {
    if b.len() != size_of::<T>() {
        return None;
    }
    // SAFETY: the length is right and every bit pattern is a valid `T` (`Wire`).
    Some(unsafe { std::ptr::read_unaligned(b.as_ptr() as *const T) })
}

/// A header followed by a slice of elements: the state and the scene samples.
pub struct Framed<'a, H> {
    pub header: H,
    /// The elements' bytes (a whole number of elements).
    pub items: &'a [u8],
    pub count: usize,
}

pub fn frame<H: Wire, T: Wire>(header: &H, items: &[T]) -> Vec<u8> {
    let mut v = Vec::with_capacity(size_of::<H>() + std::mem::size_of_val(items));
    v.extend_from_slice(bytes_of(header));
    v.extend_from_slice(slice_bytes(items));
    v
}

/// Splits a framed payload; None when it is shorter than the header or its rest is not a
/// whole number of `T`.
pub fn unframe<H: Wire, T: Wire>(b: &[u8]) -> Option<Framed<'_, H>> {
    let hs = size_of::<H>();
    if b.len() < hs || !(b.len() - hs).is_multiple_of(size_of::<T>()) {
        return None;
    }
    Some(Framed {
        header: read::<H>(&b[..hs])?,
        items: &b[hs..],
        count: (b.len() - hs) / size_of::<T>(),
    })
}

/// Copies `count` elements' bytes into a loaned, uninitialised slice of exactly `count`.
pub fn fill<T: Wire>(dst: &mut [std::mem::MaybeUninit<T>], src: &[u8]) {
    assert_eq!(std::mem::size_of_val(dst), src.len(), "slice sizes agree");
    // SAFETY: the destination holds exactly src.len() bytes and does not overlap the source.
    unsafe {
        std::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr() as *mut u8, src.len());
    }
}

/// The drag payload: who sent it (the sending bridge's node and the client's publisher, as
/// 2 x 16 bytes little-endian), then the command.
pub fn drag_frame(origin: u128, publisher: u128, cmd: &DragCommand) -> Vec<u8> {
    let mut v = Vec::with_capacity(32 + size_of::<DragCommand>());
    v.extend_from_slice(&origin.to_le_bytes());
    v.extend_from_slice(&publisher.to_le_bytes());
    v.extend_from_slice(bytes_of(cmd));
    v
}

pub fn drag_unframe(b: &[u8]) -> Option<(u128, u128, DragCommand)> {
    if b.len() != 32 + size_of::<DragCommand>() {
        return None;
    }
    let origin = u128::from_le_bytes(b[..16].try_into().ok()?);
    let publisher = u128::from_le_bytes(b[16..32].try_into().ok()?);
    Some((origin, publisher, read(&b[32..])?))
}

/// A control query's token (its attachment, and the payload of its `control/cancel`): a
/// non-zero u64, little-endian. None for anything else.
pub fn token(b: &[u8]) -> Option<u64> {
    let t = u64::from_le_bytes(b.try_into().ok()?);
    (t != 0).then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_round_trip() {
        let h = StateHeader {
            tick: 7,
            particle_count: 2,
            ..Default::default()
        };
        let ps = [
            Particle {
                position: [1.0, 2.0, 3.0],
                velocity: [4.0, 5.0, 6.0],
            },
            Particle::default(),
        ];
        let b = frame(&h, &ps);
        assert_eq!(
            b.len(),
            size_of::<StateHeader>() + 2 * size_of::<Particle>()
        );
        let f = unframe::<StateHeader, Particle>(&b).expect("a whole frame");
        assert_eq!(f.header, h);
        assert_eq!(f.count, 2);
        assert_eq!(f.items, slice_bytes(&ps));
        assert!(unframe::<StateHeader, Particle>(&b[..b.len() - 1]).is_none());
        assert!(unframe::<StateHeader, Particle>(&b[..10]).is_none());
    }

    #[test]
    fn drag_round_trip() {
        let c = DragCommand {
            handle: 3,
            particle: 9,
            vector: [1.0, -2.0, 0.5],
            ..Default::default()
        };
        let b = drag_frame(u128::MAX - 5, 42, &c);
        assert_eq!(drag_unframe(&b), Some((u128::MAX - 5, 42, c)));
        assert_eq!(drag_unframe(&b[1..]), None);
        assert!(read::<Stats>(&[0u8; 3]).is_none());
    }
}
