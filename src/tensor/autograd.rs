//! placeholder
pub struct Tape<T>(std::marker::PhantomData<T>);
impl<T> Tape<T> { pub fn new() -> Self { Tape(std::marker::PhantomData) } }
